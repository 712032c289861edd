"""formation.runtime.presence: a restarted robot whose process is back before its crash window ends is said to
rejoin at the window's end, not to be back in the team at once."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from e2e_helpers import noiseless_doc

from experiment.scenario import parse
from formation.faults.desk import FaultDesk
from formation.runtime.presence import Watch

pytestmark = pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")


def _watch(**tables: object) -> Watch:
    sc = parse(noiseless_doc(**tables), "<test>")
    return Watch(SimpleNamespace(sc=sc, desk=FaultDesk(sc)))  # type: ignore[arg-type]


def test_a_process_back_inside_its_crash_window_is_said_to_rejoin_at_the_restart_step() -> None:
    w = _watch(crashes=[{"agent": 3, "at": 1.0, "restart": 2.5}])
    sc = w.run.sc
    k_back = round(1.2 / sc.dt)  # inside [1.0, 2.5) s
    text = w._rejoin_text("robot 3", k_back)
    rejoin = round(2.5 / sc.dt)
    assert text.endswith(f"rejoins the team at step {rejoin} (t = {sc.time(rejoin):g} s), as scheduled"), text
    assert 3 in w.run.desk.down_at(rejoin - 1) and 3 not in w.run.desk.down_at(rejoin)


def test_a_process_back_after_its_window_or_never_down_gets_no_rejoin_text() -> None:
    w = _watch(crashes=[{"agent": 3, "at": 1.0, "restart": 2.5}])
    sc = w.run.sc
    assert w._rejoin_text("robot 3", round(3.0 / sc.dt)) == ""
    assert w._rejoin_text("robot 2", round(1.2 / sc.dt)) == ""  # robot 2 was never scheduled down
    assert w._rejoin_text("world", 10) == ""


def test_a_crash_without_restart_says_it_stays_down() -> None:
    w = _watch(crashes=[{"agent": 2, "at": 1.0}])
    assert w._rejoin_text("robot 2", round(1.5 / w.run.sc.dt)).endswith("keeps it down to the end")
