"""Each of ``dlfo collect``, ``teleop`` and ``train`` takes the options it reads and no others."""

from __future__ import annotations

import pytest

from dlfo.apps.cli import build_parser


def test_train_takes_its_recordings_output_and_iterations() -> None:
    args = build_parser().parse_args(["train", "--mcap", "a.mcap", "b.mcap", "-o", "out/m", "--paper",
                                      "--set", "seed=3"])
    assert (args.mcap, args.output, args.paper, args.overrides) == (["a.mcap", "b.mcap"], "out/m", True, ["seed=3"])


def test_collect_takes_an_output_but_no_recordings() -> None:
    args = build_parser().parse_args(["collect", "-o", "x.mcap"])
    assert (args.output, args.paper) == ("x.mcap", False)
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["collect", "--mcap", "x.mcap"])
    assert exc.value.code == 2


@pytest.mark.parametrize("option", [["--mcap", "x.mcap"], ["-o", "x"], ["--paper"]])
def test_teleop_refuses_the_training_options(option: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["teleop", *option])
    assert exc.value.code == 2
    assert "unrecognized arguments" in capsys.readouterr().err


def test_an_unknown_topic_is_one_line_naming_the_known_ones(capsys: pytest.CaptureFixture[str]) -> None:
    from dlfo.apps.cli import main

    assert main(["echo", "no/such", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dlfo: unknown topic 'no/such'") and "cmd/wheels" in err and "\n" not in err


def test_demo_knows_its_scenarios(capsys: pytest.CaptureFixture[str]) -> None:
    assert build_parser().parse_args(["demo", "--scenario", "payload-change"]).scenario == "payload-change"
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["demo", "--scenario", "payload_change"])
    assert exc.value.code == 2 and "invalid choice: 'payload_change'" in capsys.readouterr().err


def test_a_bench_parameter_that_is_not_json_is_named() -> None:
    from dlfo.apps.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["bench", "ros2", "--param", "clouds=abc"])
    assert str(exc.value.code).startswith("dlfo bench: --param clouds=abc: the value must be JSON")


def test_a_profile_with_a_wrong_key_is_one_line_naming_it(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    from dlfo.apps.cli import main

    prof = tmp_path / "p.yaml"
    prof.write_text("services:\n  - name: controller\n    restrat: always\n")
    assert main(["launch", str(prof)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"dlfo: profile {prof} is invalid: services.0.restrat: Extra inputs are not permitted"
