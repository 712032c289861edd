"""End-to-end, real time: a world that goes silent (frozen, as ``formation panel --backend docker pause world``
freezes its container) sets the team back by the silence, not more.

Before the robots held, they stepped on the newest pose the whole time: their estimates integrated motion that
did not happen, and the world, catching up on the periods it missed back to back, applied their commands after
the fact. A 4 s freeze raised the formation error from 0.40 to 0.57 m and cost the team 7 s; the container
test that pauses the world for 2 s ended at 0.052-0.057 m against its 0.05 bound when the machine was slow to
unpause it. Two things were wrong, and each is checked here:

- the robots: one whose newest pose is older than ``max_age`` and to which no newer pose has come for
  ``max_age`` seconds now holds its estimate and sends zero (``blind`` in its counters), so the team is frozen
  with the world and goes on from where it was;
- the world: a command taken as the freeze ended was fresh by the clock and was applied to every period the
  world then ran back to back (the bodies went on for 80 steps at the speed of one old command); a command is
  now stale once ``cmd_timeout`` of the world's steps have passed since it arrived.

Both are judged by arrival, not by the step a pose or command carries: the first version of this fix held a
robot whose poses came every period but more than 3 steps late after a partition healed (the container test of
a robot killed while its neighbour was cut off), and the team's fault detection then isolated it. Each half
alone fails this test.

The freeze is a SIGSTOP of the world's process for 4 s, past the moment the orchestrator loses sight of the
world (its liveliness lease runs out: an event, and longer than any ``max_age``).
"""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import FormationProcess, TickWatch, listening_peer, unique_ns, wait_until

from bus.procstat import cmdline

pytestmark = pytest.mark.e2e

SCENARIO = """
name = "silent-world"
n_agents = 4
duration = 20.0
dt = 0.05
seed = 3
[gains]
ko = 1.0
k1c = 0.5
k2c = 0.8
[topology]
edges = [[1, 2], [2, 3], [3, 4], [4, 1]]
[centroid]
kind = "static"
point = [1.0, 1.0]
[formation]
kind = "circle"
radius = 0.5
[initial]
positions = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]
[noise]
position_std = 0.01
[world]
robot = "point"
"""
FREEZE_AT_STEP = 60
#: How long the world stays frozen [s]: past its liveliness lease (2 s), as long as the freeze that cost 7 s.
FREEZE_S = 4.0
#: Steps every robot must have held, and the bodies stood still: 2 s of the freeze at 20 Hz.
HELD_STEPS = 40
#: The team's formation error may not rise above its value when the world froze by more than the noise does.
NOISE_MARGIN_M = 0.01


def _world_pid(proc: FormationProcess) -> int:
    for c in proc.descendants():
        args = cmdline(c.pid)
        if "world" in args[1:3]:
            return c.pid
    raise AssertionError(f"no world among {[cmdline(c.pid) for c in proc.descendants()]}")


@pytest.mark.timeout(150)
def test_a_frozen_world_freezes_the_team_and_it_goes_on_from_where_it_was(
        launch: Callable[..., FormationProcess], tmp_path: Path) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SCENARIO)
    out = tmp_path / "run"
    ns = unique_ns("sw")
    with listening_peer(ns) as (session, endpoint):
        ticks = TickWatch(session, ns)
        proc = launch(["run", spec, "--out", out, "--clock", "real", "--no-figures", "--no-export",
                       "--namespace", ns, "--connect", endpoint])
        try:
            ticks.wait_for_step(FREEZE_AT_STEP, 60.0, proc)
        finally:
            ticks.close()
    assert proc.poll() is None, proc.describe()
    world = _world_pid(proc)
    os.kill(world, signal.SIGSTOP)
    frozen = time.monotonic()
    try:
        gone = wait_until(lambda: re.search(r"no sign of world since step (\d+)", proc.stderr()), 30.0,
                          what="the orchestrator losing sight of the frozen world")
        wait_until(lambda: time.monotonic() - frozen >= FREEZE_S, FREEZE_S + 10, what="the freeze")
    finally:
        os.kill(world, signal.SIGCONT)
    assert proc.wait(90) == 0, proc.describe()
    frozen_at = int(gone.group(1))

    trace = np.load(out / "trace.npz")
    blind = []
    for i in range(1, 5):
        last = [line for line in (out / "logs" / f"agent_{i}.log").read_text().splitlines() if "counters {" in line]
        assert last, f"robot {i}'s log has no counters line"
        blind.append(ast.literal_eval(last[-1].split("counters ", 1)[1].split("}", 1)[0] + "}")["blind"])
    # every robot held while the world was silent (2 s of the 4 s at least: the lease runs out after 2 s) ...
    assert min(blind) >= HELD_STEPS, blind
    # ... so no body moved in the steps the world caught up on: before, it applied the commands the robots had
    # computed on the old pose, and the bodies went on at about a third of their speed (0.009 m a step here)
    moved = np.linalg.norm(np.diff(trace["x"], axis=0).reshape(len(trace["x"]) - 1, -1), axis=1)
    still = int(np.count_nonzero(moved[frozen_at:] < 1e-9))
    assert still >= HELD_STEPS, (still, np.round(moved[frozen_at:frozen_at + 100], 4).tolist())
    formation = trace["formation_error"]
    after = formation[frozen_at:]
    assert after.max() <= formation[frozen_at] + NOISE_MARGIN_M, (
        f"formation error {formation[frozen_at]:.3f} m when the world froze at step {frozen_at}, "
        f"{after.max():.3f} m at step {frozen_at + int(after.argmax())} after it")
    assert json.loads((out / "summary.json").read_text())["final"]["formation_error"] < 0.05
