"""A panel started before its run is up waits for it (issue 29, item 6).

The README's ``formation run --fdi exclude --out runs/fdi &`` then
``formation panel wait-step 360``: the panel may start before the run has
written its run.json (or its endpoint); it waits for it within --timeout,
saying once what it waits for, and fails as before when the run never comes.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from bus.net import NetOptions
from formation.cli import main
from formation.panel.client import PanelError, wait_for_run

pytestmark = pytest.mark.timeout(120)


def write_later(path: Path, doc: dict, after_s: float) -> threading.Thread:
    def write() -> None:
        time.sleep(after_s)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(doc))
        tmp.replace(path)

    thread = threading.Thread(target=write, daemon=True)
    thread.start()
    return thread


RUNNING = {"state": "running", "started": "2026-12-22T01:00:00+00:00", "namespace": "ux29wait",
           "endpoint": "tcp/127.0.0.1:1"}


@pytest.mark.parametrize("given", [True, False], ids=["--run DIR", "the newest run under runs/"])
def test_the_panel_waits_for_the_run_to_come_up_and_says_so_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                  given: bool) -> None:
    monkeypatch.chdir(tmp_path)
    run_dir = Path("runs/fdi")
    if not given:  # an earlier run's directory, finished: not the one the panel is for
        (tmp_path / "runs" / "latest").mkdir(parents=True)
        (tmp_path / "runs" / "latest" / "run.json").write_text(json.dumps({"state": "completed"}))
    said: list[str] = []
    writer = write_later(tmp_path / run_dir / "run.json", {k: v for k, v in RUNNING.items() if k != "endpoint"}, 0.5)
    write_later(tmp_path / run_dir / "run.json", RUNNING, 1.0)  # then its endpoint, once its session is open
    started = time.monotonic()
    target = wait_for_run(run_dir if given else None, NetOptions(), 10.0, said.append)
    assert 0.9 < time.monotonic() - started < 8.0
    assert target.namespace == "ux29wait" and target.connect == ("tcp/127.0.0.1:1",)
    assert len(said) == 1 and "waiting" in said[0] and "10 s" in said[0], said
    writer.join()


def test_a_run_that_never_comes_up_fails_as_before_after_the_timeout(tmp_path: Path) -> None:
    said: list[str] = []
    started = time.monotonic()
    with pytest.raises(PanelError, match=r"run.json: cannot read it"):
        wait_for_run(tmp_path / "nowhere", NetOptions(), 1.0, said.append)
    assert 0.9 < time.monotonic() - started < 5.0 and len(said) == 1
    (tmp_path / "run.json").write_text(json.dumps({"state": "completed"}))
    started = time.monotonic()
    with pytest.raises(PanelError, match="not running"):  # a run that has ended: at once
        wait_for_run(tmp_path, NetOptions(), 10.0, said.append)
    assert time.monotonic() - started < 1.0


def test_wait_step_started_before_the_run_waits_for_its_run_json(tmp_path: Path) -> None:
    """From the command line: the run.json comes after a second; the panel then looks for its orchestrator
    (none here, so that is what it names) instead of failing on the missing file at once."""
    write_later(tmp_path / "fdi" / "run.json", RUNNING, 1.0)
    result = CliRunner().invoke(main, ["panel", "wait-step", "360", "--run", str(tmp_path / "fdi"), "--timeout",
                                       "3"], catch_exceptions=False)
    assert result.exit_code == 1
    assert "no run's orchestrator in namespace 'ux29wait'" in result.stderr, result.stderr
