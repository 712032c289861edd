"""Shared fixtures: a small valid scenario document to mutate."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import pytest
from e2e_helpers import SMALL_SCENARIO

# The end-to-end tests' small scenario, noise off: the unit tests mutate it.
_BASE: dict[str, Any] = {k: v for k, v in SMALL_SCENARIO.items() if k != "noise"}


@pytest.fixture
def scenario_doc() -> Callable[..., dict[str, Any]]:
    """``make(**top_level_overrides)``: a fresh, valid scenario document (4 robots on a ring)."""

    def make(**overrides: Any) -> dict[str, Any]:
        doc = copy.deepcopy(_BASE)
        doc.update(copy.deepcopy(overrides))
        return doc

    return make
