"""The panel's ``lie`` with ``--excuse`` and ``--false-fdi`` (docs/resilience.md, "Lie kinds"): the command's words,
the request the fault desk applies, and ``formation sim`` of the ``replay.toml`` it writes is the run, as
``tests/test_display_blocklist.py`` checks for the other lie flags."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from e2e_helpers import paper_with
from test_display_blocklist import replay_of_live_lie

from formation.faults.desk import FaultDesk, Refused
from formation.panel import commands
from formation.panel.client import lie_args
from formation.panel.tui import parse_command
from formation.sim.simulator import run_all


def ring5(fdi: str | None = None, duration: float = 26.0):
    return paper_with(fdi, duration=duration, resilience={"mode": "blocklist"})


@pytest.mark.parametrize(("words", "entry", "fdi"), [
    ("lie 3 0.2 0 --excuse 10", {"offset": [0.2, 0.0], "excuse": 10.0}, None),
    ("lie 3 0.2 0 --false-fdi 1", {"offset": [0.2, 0.0], "false_fdi": [1]}, "exclude"),
    ("lie 3 --mode accuse --false-fdi 1,2", {"mode": "accuse", "false_fdi": [1, 2]}, "exclude"),
    ("lie 3 0.2 0 --forge-fdi 1", {"offset": [0.2, 0.0], "forge_fdi": [1]}, "exclude"),
])
def test_a_live_excuse_or_false_fdi_goes_into_replay_toml_and_formation_sim_of_it_is_the_run(
        words: str, entry: dict[str, Any], fdi: str | None) -> None:
    desk = FaultDesk(ring5(fdi))
    replay = replay_of_live_lie(desk, words, entry)
    got, want = run_all(replay), run_all(desk.scenario)
    assert np.array_equal(got[0].xhat, want[0].xhat) and np.array_equal(got[0].x, want[0].x)
    assert got[1].get("resilience") == want[1].get("resilience") and got[1].get("fdi") == want[1].get("fdi")
    if "false_fdi" in entry:  # the quorum: the liar's announcement alone excludes nobody
        assert not any(str(v) in want[1]["fdi"]["excluded"] for v in entry["false_fdi"])


def test_a_bad_excuse_or_false_fdi_is_one_line_naming_what_is_wrong() -> None:
    with pytest.raises(ValueError, match="--false-fdi x"):
        lie_args(3, [0.1, 0.0], false_fdi="x")
    with pytest.raises(ValueError, match="--forge-fdi x"):
        lie_args(3, [0.1, 0.0], forge_fdi="x")
    assert lie_args(3, [], "accuse", forge_fdi="1")[0] == {"robot": 3, "mode": "accuse", "forge_fdi": [1]}
    with pytest.raises(ValueError, match="--excuse ten"):
        parse_command("lie 3 0.1 0 --excuse ten")
    assert lie_args(3, [], "accuse", false_fdi="1")[0] == {"robot": 3, "mode": "accuse", "false_fdi": [1]}
    with pytest.raises(Refused, match=r"false_fdi.*liar itself"):
        FaultDesk(ring5("exclude")).request("lie", {"robot": 3, "offset": [0.1, 0.0], "false_fdi": [3]}, step=10)
    with pytest.raises(Refused, match="excuse"):
        FaultDesk(ring5()).request("lie", {"robot": 3, "offset": [0.1, 0.0], "excuse": -1.0}, step=10)


def test_the_panel_lie_command_has_the_flags_and_sends_them(monkeypatch: pytest.MonkeyPatch) -> None:
    help_text = CliRunner().invoke(commands.cli, ["lie", "--help"], terminal_width=200).output
    assert "--excuse SCORE" in help_text and "--false-fdi 1,2" in help_text
    sent: list[tuple[str, str, dict[str, Any]]] = []
    monkeypatch.setattr(commands, "_send", lambda ctx, op, what, *, for_s=None, **args: sent.append((op, what, args)))
    done = CliRunner().invoke(commands.cli, ["lie", "3", "0.2", "0", "--excuse", "10", "--false-fdi", "1"])
    assert done.exit_code == 0, done.output
    assert sent == [("lie", "lie 3 0.2 0 --excuse 10 --false-fdi 1",
                     {"robot": 3, "offset": [0.2, 0.0], "excuse": 10.0, "false_fdi": [1]})]
    assert "--forge-fdi 1,2" in help_text
    sent.clear()
    done = CliRunner().invoke(commands.cli, ["lie", "3", "0.2", "0", "--forge-fdi", "1"])
    assert done.exit_code == 0, done.output
    assert sent == [("lie", "lie 3 0.2 0 --forge-fdi 1", {"robot": 3, "offset": [0.2, 0.0], "forge_fdi": [1]})]
    bad = CliRunner().invoke(commands.cli, ["lie", "3", "0.2", "0", "--excuse", "0"])
    assert bad.exit_code == 2 and "--excuse" in bad.output
