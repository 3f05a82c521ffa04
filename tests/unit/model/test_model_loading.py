"""One loader for pushed weights and model files (:mod:`dlfo.model.loading`)."""

from __future__ import annotations

import hashlib
from types import SimpleNamespace

import numpy as np
import pytest

from dlfo.model import PortHamiltonianSE3, fingerprint, make_nominal, save_weights
from dlfo.model.loading import ModelRejected, load_model_file, load_pushed_model

DT = 0.05


def blob() -> bytes:
    return save_weights(PortHamiltonianSE3(make_nominal()))


def pushed(version: int, data: bytes, **kw) -> SimpleNamespace:
    fields = dict(version=version, sha256=hashlib.sha256(data).hexdigest(),
                  architecture=fingerprint(PortHamiltonianSE3(make_nominal())), blob=np.frombuffer(data, np.uint8))
    return SimpleNamespace(**{**fields, **kw})


def test_weights_and_a_file_load_to_the_same_verified_adapter(tmp_path):
    data = blob()
    path = tmp_path / "run3.safetensors"
    path.write_bytes(data)
    a, b = load_pushed_model(pushed(3, data), DT), load_model_file(path, DT)
    assert (a.version, b.version) == ("v3", "run3")
    ta, tb = a.terms(np.zeros(3), np.eye(3), np.zeros(6)), b.terms(np.zeros(3), np.eye(3), np.zeros(6))
    assert np.allclose(ta.M, tb.M) and np.allclose(ta.g, tb.g)


@pytest.mark.parametrize("change, says", [
    ({"sha256": "0" * 64}, "weights v4: checkpoint sha256 does not match"),
    ({"architecture": "other"}, "weights v4: the architecture named with the weights differs"),
])
def test_a_bad_push_is_rejected_saying_why(change, says):
    with pytest.raises(ModelRejected, match=says):
        load_pushed_model(pushed(4, blob(), **change), DT)
    with pytest.raises(ModelRejected, match="weights v4: checkpoint too short"):
        load_pushed_model(pushed(4, b"\0\0\0"), DT)


def test_an_unexpected_architecture_is_rejected_before_loading():
    with pytest.raises(ModelRejected, match="is not the expected 'x'") as exc:
        load_pushed_model(pushed(5, blob()), DT, expected_architecture="x")
    assert exc.value.subject == "weights v5"


def test_an_unstable_file_is_rejected_with_the_reason_apart(tmp_path):
    import torch

    model = PortHamiltonianSE3(make_nominal())
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    path = tmp_path / "bad.safetensors"
    path.write_bytes(save_weights(model))
    with pytest.raises(ModelRejected) as exc:
        load_model_file(path, DT)
    assert exc.value.subject == str(path) and exc.value.reason.startswith("fails the stability check")
    with pytest.raises(OSError):
        load_model_file(tmp_path / "missing.safetensors", DT)
