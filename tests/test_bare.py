"""benchmarks/bare.py: the bare-Zenoh patterns the runtime benchmarks measure against still run.

Not timed (speed lives in benchmarks/): each pattern runs a few steps of a
ring of 3 as real processes with real Zenoh sessions, and ``--work core``
must have done its work: every robot and the world wrote its own record of
real messages, which the wire decoders accept.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import bare
from bus import keys, wire
from bus.recording import read_recording

pytestmark = pytest.mark.e2e

N, STEPS = 3, 20


@pytest.mark.parametrize(("clock", "inbox"), [("sim", "ring"), ("sim", "callback"), ("real", "ring")])
def test_the_pattern_with_the_work_runs_every_step(clock: str, inbox: str, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bare.tempfile, "TemporaryDirectory", lambda prefix="": _Kept(tmp_path))
    res = bare.run_bare(N, STEPS, clock, bare.ring_neighbours(N), links="neighbours", inbox=inbox, work="core",
                        timeout_s=90.0, ns=f"test-bare-{clock}-{inbox}")
    assert res.ok, res.error
    assert len(res.ticks) == STEPS + 1
    assert len(res.robots()) == N
    ns = f"test-bare-{clock}-{inbox}"
    for i in range(1, N + 1):
        msgs = list(read_recording(tmp_path / f"agent-{i}.mcap"))
        ests = [m.payload for m in msgs if m.key == keys.estimate_key(ns, i)]
        cmds = [m.payload for m in msgs if m.key == keys.cmd_key(ns, i)]
        # one command and one estimate (of the next step) a step; lockstep puts estimate 0 first
        assert len(cmds) == STEPS and len(ests) == STEPS + (clock == "sim")
        last = wire.decode_estimate(ests[-1], sender=i, n_agents=N, dim=2)
        assert last.step == STEPS and wire.decode_cmd(cmds[-1], sender=i, n_agents=N, dim=2)["step"] == STEPS - 1
    world = list(read_recording(tmp_path / "world.mcap"))
    assert sum(m.key == keys.tick_key(ns) for m in world) == STEPS + 1
    assert sum(m.key == keys.pose_key(ns, 1) for m in world) == STEPS + 1


class _Kept:
    """A TemporaryDirectory stand-in that keeps the patterns' records in the test's own directory."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> str:
        return str(self.path)

    def __exit__(self, *exc: object) -> None:
        return None
