"""Shared fixtures: a small valid scenario document to mutate."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import pytest

_BASE: dict[str, Any] = {
    "name": "small",
    "n_agents": 4,
    "dim": 2,
    "duration": 5.0,
    "dt": 0.05,
    "seed": 3,
    "gains": {"ko": 1.0, "k1c": 0.5, "k2c": 0.8},
    "topology": {"edges": [[1, 2], [2, 3], [3, 4], [4, 1]]},
    "centroid": {"kind": "static", "point": [1.0, 1.0]},
    "formation": {"kind": "circle", "radius": 0.5},
    "initial": {"positions": [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]},
    "world": {"robot": "point"},
}


@pytest.fixture
def scenario_doc() -> Callable[..., dict[str, Any]]:
    """``make(**top_level_overrides)``: a fresh, valid scenario document (4 robots on a ring)."""

    def make(**overrides: Any) -> dict[str, Any]:
        doc = copy.deepcopy(_BASE)
        doc.update(copy.deepcopy(overrides))
        return doc

    return make
