"""Named presets: overlays on the configuration tree.

``paper`` is the paper's data sizes and training: (N, D, M, dt) = (250, 32, 40, 0.05) and
400 iterations. ``--paper`` of ``dlfo collect`` takes its ``collect`` part, ``dlfo
train`` its ``learner.iterations`` and ``dlfo demo`` all of it. A preset's values win over
the config file and ``--set``.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from typing import Any

from dlfo.config import ConfigError, DlfoConfig, validate_tree

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "collect": {"trajectories": 32, "steps": 250, "dt_s": 0.05},
        "learner": {"iterations": 400, "online_iterations": 400, "correspondences": 40},
        "registration": {"correspondences": 40},
    },
}


def _part(tree: dict[str, Any], dotted: str, name: str) -> dict[str, Any]:
    """The overlay holding only the key or section ``dotted`` of ``tree``."""
    keys = dotted.split(".")
    node: Any = tree
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            raise ConfigError(f"preset {name!r} has no {dotted!r}")
        node = node[k]
    out: dict[str, Any] = {}
    leaf = out
    for k in keys[:-1]:
        leaf = leaf.setdefault(k, {})
    leaf[keys[-1]] = copy.deepcopy(node)
    return out


def _merge(tree: dict[str, Any], overlay: dict[str, Any]) -> None:
    for k, v in overlay.items():
        if isinstance(v, dict) and isinstance(tree.get(k), dict):
            _merge(tree[k], v)
        else:
            tree[k] = copy.deepcopy(v)


def preset_overlay(name: str, only: Iterable[str] | None = None) -> dict[str, Any]:
    """The preset ``name`` as a nested dict; ``only``: just these keys or sections
    (dotted, e.g. ``collect`` or ``learner.iterations``)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r} (presets: {', '.join(PRESETS)})")
    if only is None:
        return copy.deepcopy(PRESETS[name])
    out: dict[str, Any] = {}
    for dotted in only:
        _merge(out, _part(PRESETS[name], dotted, name))
    return out


def apply_overlay(tree: dict[str, Any], overlay: dict[str, Any]) -> None:
    """Write ``overlay``'s values into the config ``tree`` (a plain dict), in place."""
    _merge(tree, overlay)


def with_preset(cfg: DlfoConfig, name: str, only: Iterable[str] | None = None) -> DlfoConfig:
    """``cfg`` with the values of preset ``name`` (or only the keys ``only``), validated."""
    tree = cfg.model_dump(mode="json")
    apply_overlay(tree, preset_overlay(name, only))
    return validate_tree(tree)
