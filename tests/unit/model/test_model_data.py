"""The one data set container: numpy arrays, shapes checked on construction, tensors for
the fitting loop on request."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dlfo.model.data import TrajectorySet

D, N, P = 3, 5, 4


def _set(**overrides) -> TrajectorySet:
    x0 = np.zeros((D, 18))
    x0[:, 3:12] = np.eye(3).reshape(9)
    fields = dict(u=np.ones((D, N, 2)), src=np.zeros((D, N, P, 3), np.float32),
                  dst=np.zeros((D, N, P, 3), np.float32), dt=0.05, x0=x0,
                  states=np.repeat(x0[:, None], N + 1, axis=1), stamps=np.zeros((D, N + 1), np.int64))
    return TrajectorySet(**{**fields, **overrides})


@pytest.mark.parametrize(("name", "value"), [
    ("src", np.zeros((D, N, P, 2))), ("dst", np.zeros((D, N, P + 1, 3))), ("normals", np.zeros((D, N, 3))),
    ("mask", np.ones((D, N), bool)), ("x0", np.zeros((D, 12))), ("stamps", np.zeros((D, N), np.int64)),
    ("states", np.zeros((D, N, 18))), ("u_mask", np.ones((D, N + 1), bool)),
])
def test_a_wrong_shape_is_refused_naming_the_field(name, value):
    with pytest.raises(ValueError, match=rf"TrajectorySet\.{name} must be"):
        _set(**{name: value})


def test_tensors_dt_and_masks_of_another_kind_are_refused():
    with pytest.raises(TypeError, match=r"TrajectorySet\.u must be a numpy array"):
        _set(u=torch.ones(D, N, 2))
    with pytest.raises(ValueError, match=r"TrajectorySet\.mask must be bool"):
        _set(mask=np.ones((D, N, P)))
    with pytest.raises(ValueError, match=r"TrajectorySet\.dt must be positive"):
        _set(dt=0.0)


def test_missing_masks_mean_all_valid_and_selection_keeps_every_field():
    ts = _set(input_mode="velocity", info={"source": "test"})
    assert ts.mask.shape == (D, N, P) and ts.mask.all() and ts.u_mask.all()
    assert (ts.n_trajectories, ts.n_steps, ts.shape) == (D, N, (D, N, P))
    train, held = ts.split(1)
    assert train.n_trajectories == 2 and held.n_trajectories == 1 and held.input_mode == "velocity"
    assert held.info["source"] == "test" and held.info["trajectories"] == 1 and held.stamps.shape == (1, N + 1)
    assert held.normals is None
    again = TrajectorySet(dt=ts.dt, **ts.arrays())
    for name, arr in ts.arrays().items():
        np.testing.assert_array_equal(getattr(again, name), arr)
    assert "normals" not in ts.arrays()


def test_tensors_for_fitting():
    ts = _set()
    t = ts.to_torch("float32")
    assert t.u.dtype == t.src.dtype == t.x0.dtype == t.states.dtype == torch.float32
    assert t.mask.dtype == torch.bool and t.u_mask is None and t.normals is None and t.dt == ts.dt
    assert ts.to_torch().u.dtype == torch.float64 and ts.to_torch().src.dtype == torch.float32  # as stored
    states = ts.states.copy()
    states[0, 2] = np.nan  # incomplete truth supervises and scores nothing
    u_mask = np.ones((D, N), bool)
    u_mask[1, 3] = False
    partial = dataclasses.replace(ts, states=states, u_mask=u_mask)
    assert partial.known_states() is None and partial.to_torch().states is None
    assert partial.to_torch().u_mask.tolist() == u_mask.tolist()
    assert partial.complete_truth().n_trajectories == 1  # trajectory 2: truth and inputs all known
