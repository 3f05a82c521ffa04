"""Write the Foxglove layout for a dlfo robot: 3D scene, plots, logs, raw messages.

    .venv/bin/python deploy/foxglove/make_layout.py > deploy/foxglove/dlfo-layout.json
    .venv/bin/python deploy/foxglove/make_layout.py --robot jackal1 > jackal1-layout.json

The same layout serves a live ``dlfo view`` connection and a recorded ``run.mcap``: both
carry the topics named here (see ``dlfo.recording.views``). Built with foxglove-sdk's
``foxglove.layouts``.
"""

from __future__ import annotations

import argparse
import json

import foxglove.layouts as fl


def layout(robot: str) -> dict:
    r = f"/{robot}"
    scene = fl.ThreeDeePanel(title="scene", config=fl.ThreeDeeConfig(
        follow_tf=f"{robot}/base_link", fixed_frame=f"{robot}/world", follow_mode="follow-position",
        topics={
            f"{r}/lidar/scan": fl.BaseRendererPointCloudTopicSettings(visible=True, point_size=2.0),
            f"{r}/lidar/points": fl.BaseRendererPointCloudTopicSettings(visible=True, point_size=1.5),
            f"{r}/reference/path": fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.03),
            f"{r}/path/actual": fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.03),
            f"{r}/state/truth/pose": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow"),
        }))

    def plot(title: str, *series: tuple[str, str]) -> fl.PlotPanel:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            # receive time: the run's one clock (simulation time in lockstep runs)
            paths=[fl.PlotSeries(value=value, label=label, enabled=True, timestamp_method="receiveTime")
                   for value, label in series],
            show_legend=True))

    tracking = plot("tracking error",
                    (f"{r}/controller/status.position_error_m", "position error [m]"),
                    (f"{r}/controller/status.yaw_error_rad", "yaw error [rad]"))
    commands = plot("wheel commands", (f"{r}/cmd/wheels.left", "left"), (f"{r}/cmd/wheels.right", "right"),
                    (f"{r}/robot/applied.left", "applied left"), (f"{r}/robot/applied.right", "applied right"))
    model = plot("model", (f"{r}/model/weights.version", "version pushed"),
                 (f"{r}/model/weights.metrics.heldout_pos_err_m", "held-out error [m]"),
                 (f"{r}/status/learner.info.metric_final_loss", "learner loss"))
    logs = fl.LogPanel(title="diagnostics", config=fl.LogConfig(topic_to_render=f"{r}/diagnostics"))
    raw = fl.RawMessagesPanel(title="controller status", config=fl.RawMessagesConfig(
        topic_path=f"{r}/controller/status"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=tracking), fl.SplitItem(content=commands), fl.SplitItem(content=model)])
    bottom = fl.SplitContainer(direction="row", items=[fl.SplitItem(content=logs), fl.SplitItem(content=raw)])
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=scene), fl.SplitItem(proportion=1, content=bottom)])
    content = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=left), fl.SplitItem(proportion=2, content=right)])
    return json.loads(fl.Layout(content=content).to_json())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="jackal0", help="robot id (bus.robot_id)")
    print(json.dumps(layout(parser.parse_args().robot), indent=2))


if __name__ == "__main__":
    main()
