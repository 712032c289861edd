"""Shared fixtures: a small valid scenario document to mutate; ``launch`` for end-to-end tests."""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from e2e_helpers import SMALL_SCENARIO, FormationProcess, start_formation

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


@pytest.fixture
def launch(tmp_path: Path) -> Iterator[Callable[..., FormationProcess]]:
    """Start ``formation`` commands; whatever still runs at teardown is SIGKILLed by pid."""
    started: list[FormationProcess] = []

    def start(args: list[str], name: str = "formation") -> FormationProcess:
        proc = start_formation(args, tmp_path / "proc", name=name)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        proc.cleanup()
