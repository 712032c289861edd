"""The blocklist shows where FDI shows (issue 31 §5): the panel's ``isolated`` column, Foxglove's red ring
(export, its ``--png`` preview, and the live view's folding), Fig. 6, and live lies of every mode written
to ``replay.toml`` so that ``formation sim`` of it equals the run's own scenario.

Fast: one ``formation sim`` of the paper's ring with robot 3 lying by 20 cm from 21 s (30 s), no processes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from e2e_helpers import paper_with

from agents.accuse import AccuseEvent
from experiment.scenario import Scenario, dumps, loads
from formation.faults.desk import FaultDesk, Refused
from formation.foxglove import export as fx
from formation.foxglove.channels import fdi_flags, fold_fdi_flag
from formation.foxglove.scene import FLAG_COLOUR
from formation.panel.client import isolated_text, lie_args, shows_isolated
from formation.panel.commands import format_status
from formation.panel.tui import parse_command, robot_cells
from formation.sim.simulator import simulate

LIE_AT = 21.0


def ring5(lies: list[dict] | None = None, duration: float = 30.0):
    return paper_with(None, duration=duration, robot_faults=lies or [], resilience={"mode": "blocklist"})


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from formation.cli.commands import main

    tmp = tmp_path_factory.mktemp("blocklist")
    spec = tmp / "lie.toml"
    spec.write_text(dumps(ring5([{"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0]}]).raw))
    done = CliRunner().invoke(main, ["sim", str(spec), "--out", str(tmp / "sim")], catch_exceptions=False)
    assert done.exit_code == 0, done.output
    return tmp / "sim"


def test_a_robot_is_flagged_blocklisted_once_f_plus_1_robots_blocklisted_it_a_liar_alone_never() -> None:
    liar_only = [AccuseEvent(400, 3, "blocklisted", 4)]  # a forging liar's own view of honest robot 4
    assert fdi_flags(liar_only, 500, quorum=2) == {}
    team = [*liar_only, AccuseEvent(440, 1, "blocklisted", 4), AccuseEvent(440, 2, "accused", 5, 3.0)]
    assert fdi_flags(team, 439, quorum=2) == {}
    assert fdi_flags(team, 440, quorum=2) == {4: "blocklisted"}  # an accusation alone flags nobody
    flags: dict[int, str] = {}
    fold_fdi_flag(flags, AccuseEvent(1, 1, "blocklisted", 4))  # no tally given: FDI's folding, unchanged
    assert flags == {}


def test_fig6_and_the_foxglove_export_show_the_blocklisted_liar_with_a_red_ring(sim_dir: Path, tmp_path: Path) -> None:
    assert (sim_dir / "fig6_accusations.png").stat().st_size > 10_000
    assert not (sim_dir / "fig5_residuals.png").exists()
    bl = {e["target"]: e["step"] for e in map(json.loads, (sim_dir / "resilience.jsonl").read_text().splitlines())
          if e["event"] == "blocklisted"}
    assert bl == {3: 440}
    out = fx.export(sim_dir, tmp_path / "f.mcap")
    scenes = [(t, msg) for topic, t, msg in fx.iter_messages(out) if topic == "/world/robots"]
    for t, msg in scenes:
        by_id = {e.texts[0].text.split()[0]: e for e in msg.entities}
        flagged = {k for k, e in by_id.items() if len(e.cylinders) == 2}  # the body and the red ring
        label = by_id["3"].texts[0].text
        if t < round(22.0 * 1e9):
            assert flagged == set() and label == "3"
        else:
            assert flagged == {"3"} and label == "3 blocklisted"
            ring = by_id["3"].cylinders[1].color
            assert (ring.r, ring.g) == pytest.approx((FLAG_COLOUR[0], FLAG_COLOUR[1]))
    assert scenes[-1][0] >= round(29.0 * 1e9)


def test_the_png_preview_draws_the_ring(sim_dir: Path, tmp_path: Path) -> None:
    from formation.foxglove import preview

    out = fx.export(sim_dir, tmp_path / "f.mcap")
    svg = preview.draw_scene(out, tmp_path / "scene.svg", times_s=[20.5, 25.5, 30.0])
    assert svg.read_text().count('id="flag-ring') == 2  # the 2nd and 3rd instants, robot 3 only


def test_the_panel_names_who_accused_and_who_blocklisted_a_robot() -> None:
    doc = {"step": 500, "n_steps": 600, "t": 25.0, "clock": "lockstep", "version": 0, "fdi": None,
           "resilience": {"mode": "blocklist", "f": 1}, "dt": 0.05, "links": [], "faults": [],
           "robots": {str(i): {"down": False, "alive": True, "last_step": 500, "neighbours": [],
                               "accused_by": [2, 4] if i == 3 else [], "blocklisted_by": [1, 2, 4, 5] if i == 3 else []}
                      for i in range(1, 6)}}
    assert shows_isolated(doc) and not shows_isolated({**doc, "resilience": {"mode": "trimmed", "f": 1}})
    assert isolated_text(doc["robots"]["3"]) == "blocklisted by 1,2,4,5"
    assert isolated_text({"accused_by": [2]}) == "accused by 2" and isolated_text(doc["robots"]["1"]) == "-"
    lines = format_status(doc)
    assert lines[2].endswith("  isolated") and lines[5].endswith("  blocklisted by 1,2,4,5")
    cells = dict(robot_cells(doc))
    assert str(cells["3"]["isolated"]) == "blocklisted by 1,2,4,5" and cells["3"]["isolated"].style == "bold red"


def replay_of_live_lie(desk: FaultDesk, words: str, entry: dict) -> Scenario:
    """The panel's ``words`` (a lie of robot 3) applied by ``desk`` at step 420 (t = 21 s), and the scenario
    ``replay.toml`` would hold: its one lie carries ``entry``'s keys and the start."""
    op, args, label = parse_command(words)
    assert op == "lie" and label.startswith("lie 3")
    desk.request(op, args, step=420)
    replay = loads(dumps(desk.scenario.to_doc()))
    (lie,) = replay.to_doc()["robot_faults"]
    assert {k: v for k, v in lie.items() if k in entry} == entry and lie["start"] == pytest.approx(21.0)
    return replay


@pytest.mark.parametrize(("words", "entry"), [
    ("lie 3 0.2 0", {"offset": [0.2, 0.0]}),
    ("lie 3 0.05 0 --mode drift --blocks all", {"mode": "drift", "rate": [0.05, 0.0], "blocks": [1, 2, 3, 4, 5]}),
    ("lie 3 0.3 --mode noise --blocks 1,3", {"mode": "noise", "std": 0.3, "blocks": [1, 3]}),
    ("lie 3 --mode frozen", {"mode": "frozen"}),
    ("lie 3 --mode accuse --accuse 2,4", {"mode": "accuse", "accuse": [2, 4]}),
    ("lie 3 --mode accuse --forge 2:4,5:4", {"mode": "accuse", "forge": [[2, 4], [5, 4]]}),
])
def test_a_live_lie_of_every_mode_goes_into_replay_toml_and_formation_sim_of_it_is_the_run(
        words: str, entry: dict) -> None:
    sc = ring5(duration=24.0)
    desk = FaultDesk(sc)
    replay = replay_of_live_lie(desk, words, entry)
    got, want = simulate(replay), simulate(desk.scenario)
    assert np.array_equal(got.xhat, want.xhat) and np.array_equal(got.x, want.x)


def test_a_bad_lie_is_one_line_naming_what_is_wrong() -> None:
    for args, why in (((3, [0.1], "frozen"), "takes no numbers"), ((3, [], "noise"), "one STD"),
                      ((3, [], "accuse"), "needs --accuse or --forge")):
        with pytest.raises(ValueError, match=why):
            lie_args(*args)
    with pytest.raises(ValueError, match="--forge 2-4"):
        lie_args(3, [], "accuse", forge="2-4")
    with pytest.raises(Refused, match="forge"):
        FaultDesk(ring5()).request("lie", {"robot": 3, "mode": "accuse", "forge": [[3, 4]]}, step=10)
