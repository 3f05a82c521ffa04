"""Learning the simulated Jackal's dynamics from its point clouds only, through the
registration service, and the online learner pushing models over the bus."""

from __future__ import annotations

import subprocess

import pytest
import torch

from dlfo.apps.collect import collect
from dlfo.config import load_config
from dlfo.learning.dataset import Recording, build_trajectories
from dlfo.model import FitParams, PortHamiltonianSE3, fit, make_nominal, open_loop_error
from dlfo.runtime.bus import Bus
from dlfo.wire import topics
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PIPELINE = ["sim.clock=lockstep", "lidar_ingest.lossless=true", "registration.lossless=true"]


def _start(names, sets):
    return [subprocess.Popen(dlfo_argv("run", n, *set_args(sets)), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True) for n in names]


def _wait_sim(cfg):
    got = []
    with Bus(cfg.bus, "probe", liveliness=False, status=False) as bus:
        bus.subscribe(topics.STATE_TRUTH, got.append)
        wait_for(lambda: got, 40, what="simulator up")


@pytest.mark.timeout(420)
def test_model_learned_from_clouds_beats_nominal_10x_and_matches_state_supervision(tmp_path, bus_sets):
    sets = bus_sets + PIPELINE + ["collect.trajectories=8", "collect.steps=100", "seed=1"]
    procs = _start(["sim_robot", "lidar_ingest", "registration"], sets)
    try:
        cfg = load_config(None, sets)
        _wait_sim(cfg)
        collect(cfg, tmp_path / "data.mcap")
    finally:
        for p in procs:
            stop_process(p)
    ts = build_trajectories(Recording.from_mcap([tmp_path / "data.mcap"]), dt=0.05, m_corr=40)
    assert ts.info["pairs_used"] >= 0.9 * ts.info["intervals"]  # registration kept up (lossless)
    train_set, test_set = ts.split(2)
    torch.manual_seed(0)
    learned = PortHamiltonianSE3(make_nominal(robot="sim"))
    res = fit(learned, train_set, FitParams(iterations=150))  # correspondences only
    supervised = PortHamiltonianSE3(make_nominal(robot="sim"))
    fit(supervised, train_set, FitParams(iterations=150, supervision="state", initial_state="true"))
    nominal = PortHamiltonianSE3(make_nominal(robot="sim"))
    err = {name: open_loop_error(mdl, test_set.states, test_set.u, 0.05, horizon_s=2.0)["mean_m"]
           for name, mdl in [("nominal", nominal), ("learned", learned), ("supervised", supervised)]}
    print("held-out 2 s position error [m]:", err)
    assert not res.diverged
    assert err["learned"] * 10 <= err["nominal"]
    assert err["learned"] <= 1.5 * err["supervised"]


@pytest.mark.timeout(300)
def test_online_learner_pushes_improving_models(tmp_path, bus_sets):
    sets = bus_sets + PIPELINE + ["collect.trajectories=4", "collect.steps=80",
                                  "learner.retrain_every_intervals=100", "learner.online_iterations=40",
                                  "learner.min_train_trajectories=2",
                                  f"learner.checkpoint_dir={tmp_path / 'ckpt'}"]
    procs = _start(["sim_robot", "lidar_ingest", "registration", "learner"], sets)
    pushed = []
    try:
        cfg = load_config(None, sets)
        _wait_sim(cfg)
        with Bus(cfg.bus, "watcher") as bus:
            bus.subscribe(topics.MODEL_WEIGHTS, pushed.append)
            collect(cfg, tmp_path / "data.mcap")
            wait_for(lambda: pushed, 120, what="a pushed model")
        # the learner restarts from its checkpoint and republishes it for late joiners
        stop_process(procs[-1])
        procs[-1] = _start(["learner"], sets)[0]
        again = []
        with Bus(cfg.bus, "late") as bus:
            bus.subscribe(topics.MODEL_WEIGHTS, again.append)
            wait_for(lambda: again, 60, what="the checkpointed model after a restart")
    finally:
        for p in procs:
            stop_process(p)
    versions = [w.version for w in pushed]
    assert versions == sorted(set(versions)) and versions[0] >= 1
    for w in pushed:  # every pushed model beat the nominal one on the same held-out data
        assert w.metrics["heldout_pos_err_m"] < w.metrics["heldout_pos_err_nominal_m"]
    assert again[-1].version == pushed[-1].version and again[-1].sha256 == pushed[-1].sha256
    assert (tmp_path / "ckpt" / "latest.safetensors").exists()
