"""Shared fixtures: ``launch`` for end-to-end tests. Shared functions are in :mod:`e2e_helpers`."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from e2e_helpers import FormationProcess, start_formation

# A shell starts a background job (`.ci/run ... &` from a script) with SIGINT ignored, and an ignored signal
# stays ignored across exec: every `formation` the tests start would then ignore the Ctrl-C that the interrupt
# tests send, as a background job should. The tests stand for a user at a terminal, so their children start
# with SIGINT at its default (a handler, unlike SIG_IGN, is reset by exec).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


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
