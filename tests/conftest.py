"""Shared fixtures: ``launch`` for end-to-end tests. Shared functions are in :mod:`e2e_helpers`."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from e2e_helpers import FormationProcess, start_formation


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
