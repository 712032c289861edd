"""A snapshot of a live run: its results as far as it got, drawn elsewhere, its directory only read.

Floor 5 (the application), :mod:`formation.results`. ``formation plot DIR`` on a directory whose lock
another process holds (:mod:`formation.results.owner`) writes nothing into ``DIR``: :func:`snapshot` copies
what the run has written so far into a directory of its own and rebuilds the results there.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from agents.tasks import FloatArray
from experiment.scenario import Scenario, ScenarioError, loads
from formation.results.owner import hold
from formation.results.rundir import OutDirError, prepare_out_dir, read_json, rebuild

__all__ = ["SNAPSHOT_STATE", "snapshot"]

#: ``run.json``'s state in a snapshot of a live run (also what :func:`formation.results.rundir.partial_note`
#: says in the figures' titles).
SNAPSHOT_STATE = "snapshot"


def _replay_text(run_dir: Path) -> str | None:
    """``replay.toml``'s text when it parses (the orchestrator rewrites it at every live fault)."""
    path = run_dir / "replay.toml"
    try:
        text = path.read_text()
        loads(text, str(path))
    except (OSError, ScenarioError, ValueError):
        return None
    return text


def snapshot(run_dir: Path, into: Path, *, twin: Callable[[Scenario], FloatArray] | None
             ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Results and figures of a live run as far as it got, in ``into``; ``run_dir`` is only read.

    Copies ``run.json`` (its state then ``snapshot``), ``scenario.toml``, ``replay.toml`` (when it parses)
    and the records in ``run_dir/records`` (each up to its last whole message) into ``into`` and rebuilds
    there (:func:`formation.results.rundir.rebuild`). Returns the summary and the run info, as ``rebuild``.

    Raises
    ------
    OutDirError
        ``into`` is inside ``run_dir``, holds other files, or is live itself; or there is nothing to draw
        yet (no run.json, no step recorded).
    """
    from bus.records import RECORDS_DIR, record_files

    src, dst = run_dir.resolve(), into.resolve()
    if dst == src or src in dst.parents:
        raise OutDirError(f"{into} is inside {run_dir}: a snapshot of a live run is drawn elsewhere")
    if not (run_dir / "run.json").is_file():
        raise OutDirError(f"{run_dir}: no run.json yet (the run is starting): nothing to draw")
    with hold(into, "plot"):
        prepare_out_dir(into)
        info = read_json(run_dir / "run.json")
        info.update(state=SNAPSHOT_STATE, snapshot_of=str(src),
                    snapshot_taken=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"))
        (into / "run.json").write_text(json.dumps(info, indent=2) + "\n")
        if (run_dir / "scenario.toml").is_file():
            shutil.copyfile(run_dir / "scenario.toml", into / "scenario.toml")
        replay = _replay_text(run_dir)
        if replay is not None:
            (into / "replay.toml").write_text(replay)
        (into / RECORDS_DIR).mkdir()
        for path in record_files(run_dir / RECORDS_DIR):
            with contextlib.suppress(FileNotFoundError):
                shutil.copyfile(path, into / RECORDS_DIR / path.name)
        if not record_files(into / RECORDS_DIR):
            raise OutDirError(f"{run_dir}/records holds no record yet (the processes of a run spawned "
                              "elsewhere keep theirs until the end): nothing to draw")
        return rebuild(into, twin=twin)
