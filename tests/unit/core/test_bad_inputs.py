"""Files that are missing or are not what they should be stop the command with one line naming them."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
from mcap.exceptions import InvalidMagic

from dlfo.apps.cli import main
from dlfo.config import ConfigError
from dlfo.recording import mcaplog


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


def test_replay_of_a_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "none.mcap"
    assert main(["replay", str(missing)]) == 2
    assert _one_line(capsys) == f"dlfo: {missing}: No such file or directory"


@pytest.mark.parametrize("command", [["replay"], ["record", "--recover"]])
def test_a_file_that_is_not_mcap(command: list[str], tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"garbage\n" * 10)
    out = tmp_path / "out.mcap"
    with pytest.raises(SystemExit) as exc:
        main([*command, str(junk), "-o", str(out)] if "--recover" in command else [*command, str(junk)])
    assert str(exc.value.code).startswith(f"dlfo: {junk}: not a readable MCAP file")
    assert not out.exists()


def test_recover_refuses_a_non_mcap_file_before_writing(tmp_path: Path) -> None:
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(InvalidMagic):
        mcaplog.recover(tmp_path / "empty.mcap", tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


@pytest.mark.parametrize("content, says", [(None, "No such file or directory"), (b"bad", "checkpoint too short")])
def test_a_controller_model_file_that_does_not_load_names_the_key(tmp_path: Path, content: bytes | None,
                                                                   says: str) -> None:
    from dlfo_services.controller.main import ControllerService

    path = tmp_path / "m.safetensors"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ConfigError) as exc:
        ControllerService._initial_model(SimpleNamespace(dt=0.05), str(path))
    assert str(exc.value) == f"controller.model={path}: {says}"
