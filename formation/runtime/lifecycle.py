"""A run's lifecycle around its processes: the directory before, the results after, and what is said of them.

Floor 5 (the application), :mod:`formation.runtime`.

Before anything is spawned, :func:`begin` writes ``DIR/scenario.toml`` and a first ``DIR/run.json``
(``state: running``). At the end :func:`collect_records` merges every record into ``DIR/recording.mcap``,
the results are rebuilt from it (:func:`formation.results.rundir.write_results`; :func:`salvage` after a
failure or an interrupt, up to the step the run reached), and :func:`export` writes ``DIR/foxglove.mcap``.
"""

from __future__ import annotations

import datetime
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Literal

import zenoh

from bus import keys
from bus.recording import Recorder
from bus.records import FETCH_LIVE_WAIT_S, FETCH_WAIT_S, RECORDS_DIR, fetch_record, record_files, record_stem
from formation.results import rundir as results
from formation.results.rundir import OutDirError
from formation.runtime.state import Outcome, RunError, RunOptions, RunState
from formation.sim.simulator import twin_formation

__all__ = ["begin", "collect_records", "describe_partial", "end_reason", "export", "salvage"]


def begin(run: RunState) -> dict[str, Any]:
    """The directory, ``scenario.toml`` and a first ``run.json``, before anything is spawned; the run's info."""
    opts, sc = run.opts, run.sc
    # --spawn none: the processes (containers) write their own logs into DIR/logs, maybe already
    results.prepare_out_dir(run.out, keep=frozenset({"logs"}) if opts.spawn == "none" else frozenset())
    results.write_scenario(run.out, sc)
    if opts.fdi is not None or opts.resilience is not None:  # the children run DIR/scenario.toml
        run.spec = str((run.out / "scenario.toml").resolve())
    run_info = {
        "state": "running", "scenario": sc.name, "clock": opts.clock, "robot": sc.world.robot,
        "namespace": run.ns, "links": opts.links, "n_agents": sc.n_agents,
        "n_steps": sc.n_steps, "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": sys.argv, "orchestrator_pid": os.getpid(), "restart_policy": opts.restart,
        "secure": os.path.abspath(run.net.secure) if run.net.secure is not None else None,
        "fdi": sc.fdi.action if sc.fdi is not None else None,
        "resilience": sc.resilience.mode if sc.resilience is not None else None,
    }
    results.write_json(run.out / "run.json", run_info)
    return run_info


def export(out: Path, opts: RunOptions) -> None:
    """``DIR/foxglove.mcap``: the run as Foxglove decodes it, to open as it is. A failure only warns:
    the results are written (``formation export DIR`` tries again)."""
    if not opts.export:
        return
    try:
        from formation.foxglove.export import export as export_run

        export_run(out)
    except KeyboardInterrupt:
        print(f"orchestrator: foxglove.mcap not written (interrupted); `formation export {out}` "
              "writes it", file=sys.stderr, flush=True)
    except Exception as exc:  # noqa: BLE001 - never fail a run whose results are written
        print(f"orchestrator: warning: foxglove.mcap not written: {type(exc).__name__}: {exc}",
              file=sys.stderr, flush=True)


def salvage(run: RunState, state: Literal["interrupted", "failed"], wall: float, exc: BaseException,
            run_info: dict[str, Any], end_info: dict[str, Any]) -> Outcome:
    """After a failure or an interrupt: results from what the recording holds, up to where the run got."""
    error = str(exc) if isinstance(exc, RunError) else None
    info = {**run_info, "state": state, "wall_time": round(wall, 3), "error": error, **end_info}
    try:
        summ, stats = results.write_results(run.out, run.desk.scenario, run.ns, wall_time=wall,
                                            run_info=info, twin=twin_formation, draw=run.opts.figures,
                                            partial=True)
    except OutDirError as why:  # nothing recorded yet
        results.write_json(run.out / "run.json", {**info, "last_step": -1})
        return Outcome(state, None, -1, error, str(why))
    except KeyboardInterrupt:  # a second Ctrl-C: leave the recording for `formation plot`
        results.write_json(run.out / "run.json", info)
        return Outcome(state, None, run.last_step, error,
                       f"interrupted again; `formation plot {run.out}` rebuilds the results")
    except Exception as why:  # noqa: BLE001 - never mask the run's own error with this one
        results.write_json(run.out / "run.json", info)
        return Outcome(state, None, run.last_step, error,
                       f"rebuilding them failed: {type(why).__name__}: {why}")
    export(run.out, run.opts)
    return Outcome(state, summ, stats["last_step"], error)


def collect_records(session: zenoh.Session, run: RunState, remote_roles: list[str], record: Recorder | None,
                    run_info: dict[str, Any], up_at_stop: frozenset[str] = frozenset()) -> None:
    """The end: fetch the records kept elsewhere, close our own, merge all into ``DIR/recording.mcap``.

    A process that was up when the run stopped (``up_at_stop``) serves its record while it waits for the
    orchestrator to leave, so it is asked for nearly that long (:data:`bus.records.FETCH_LIVE_WAIT_S`),
    saying so every few seconds; the others for :data:`bus.records.FETCH_WAIT_S`. A record that cannot be
    fetched is named with the command that merges it later; a record cut short (a killed process) is
    merged up to its last whole message, and said."""
    out = run.out
    records = out / RECORDS_DIR
    missing: list[str] = []
    roles = remote_roles

    def fetch(role: str) -> tuple[list[Path], str | None]:
        label = keys.role_label(role)
        wait = FETCH_LIVE_WAIT_S if role in up_at_stop else FETCH_WAIT_S
        return fetch_record(session, run.ns, role, records, wait=wait,
                            say=lambda what: print(f"orchestrator: {label}'s record: {what}", file=sys.stderr,
                                                   flush=True))

    with ThreadPoolExecutor(max_workers=max(1, min(16, len(roles)))) as pool:  # each may wait for its process
        fetched = list(pool.map(fetch, roles))
    for role, (_, why) in zip(roles, fetched, strict=True):
        label = keys.role_label(role)
        if why is not None:
            have = bool(record_files(records, record_stem(role)))
            missing.append(role)
            print(f"orchestrator: {label}'s record {'is incomplete' if have else 'was not fetched'} ({why}); "
                  f"copy its {record_stem(role)}*.mcap from where it ran (its --record-dir, else "
                  f"formation-records/ in its temporary directory) and run `formation merge {out} "
                  "FILE...`", file=sys.stderr, flush=True)
    if record is not None:
        record.close()
    from formation.results.rundir import merge_dir_records

    try:
        for line in merge_dir_records(out):
            print(f"orchestrator: {line}", file=sys.stderr, flush=True)
    except (OSError, ValueError) as exc:
        print(f"orchestrator: merging the records failed ({type(exc).__name__}: {exc}); "
              f"`formation merge {out}` tries again", file=sys.stderr, flush=True)
    run_info["records_missing"] = [keys.role_label(r) for r in missing]


def end_reason(exc: BaseException | None) -> str:
    """The ``stop`` command's reason: ``completed``, ``interrupted`` or ``failed: <the error's first line>``."""
    if exc is None:
        return "completed"
    if isinstance(exc, RunError):
        return "failed: " + (str(exc).splitlines() or [""])[0][:300]
    return "interrupted"


def describe_partial(orch: Any) -> str:
    """One line on what an interrupted or failed run left in its directory (``orch``: the
    :class:`~formation.runtime.orchestrator.Orchestrator`, or anything with its ``outcome``, ``sc``, ``out``
    and ``opts``)."""
    o, sc, out = orch.outcome, orch.sc, orch.out
    if o.summary is None:
        return f"no results written ({o.note})" if o.note else "no results written"
    what = "trace.npz, summary.json" + (" and figures" if orch.opts.figures else "")
    partial = o.summary.get("partial")
    if not isinstance(partial, dict):  # stopped after the last step, e.g. while it wrote its Foxglove export
        return f"every one of its {sc.n_steps} steps was done: {what} in {out}"
    return f"reached step {o.last_step} of {sc.n_steps} (t = {partial['t']:g} s): partial {what} in {out}"
