"""A run or sim directory: what goes in it, and the results rebuilt from what a run recorded.

Floor 5 (the application). Both ``formation sim`` and ``formation run`` write
into ``DIR``; :func:`prepare_out_dir` treats a non-empty ``DIR`` the same way
for both: it clears the files this project writes and refuses a directory
that holds anything else. A run writes ``DIR/scenario.toml`` and a first
``DIR/run.json`` before it spawns anything, so that whatever happens next
(Ctrl-C, a crash, SIGKILL of the orchestrator) :func:`rebuild` can turn the
recording into ``trace.npz``, ``summary.json`` and the figures.
"""

from __future__ import annotations

import contextlib
import filecmp
import json
import shutil
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from agents.fdi import FdiEvent
from agents.tasks import FloatArray
from bus.recording import MCAP_MAGIC
from experiment.scenario import Scenario, loads
from formation.results.metrics import on_grid
from formation.results.owner import LOCK_NAME, DirBusy, OutDirError, holder
from formation.results.recovery import figure_windows, windows_entry  # figure_windows: named here too
from formation.results.replay import Coverage, read_run
from formation.results.trace import Trace, scenario_summary

__all__ = [
    "KNOWN_OUTPUTS",
    "OutDirError",
    "figure_windows",
    "incomplete_entry",
    "incomplete_line",
    "partial_note",
    "prepare_out_dir",
    "read_json",
    "rebuild",
    "write_json",
    "write_results",
]

#: The figure files (``formation.results.figures.FIGURES``, not imported here: matplotlib is
#: large, and the orchestrator forks every process of a run from its own image).
FIGURE_FILES = ("fig2_estimates.png", "fig3_paths.png", "fig4_task_errors.png", "errors.png")
#: Drawn when the run had fault detection on (``formation.results.figures.fig5_residuals``).
FDI_FIGURE = "fig5_residuals.png"
#: Drawn when the run had the blocklist on (``formation.results.figures.fig6_accusations``).
RESILIENCE_FIGURE = "fig6_accusations.png"

#: Every name ``formation sim`` and ``formation run`` write into their directory.
KNOWN_OUTPUTS = frozenset({
    "summary.json", "trace.npz", "status.json", "run.json", "recording.mcap", "scenario.toml", "logs",
    "records", ".recording.mcap.merging",
    "faults.jsonl", "fdi.jsonl", "resilience.jsonl", "replay.toml", "foxglove.mcap", "foxglove.mcap.tmp", *FIGURE_FILES,
    FDI_FIGURE, RESILIENCE_FIGURE,
    # what write_json leaves if it is killed between writing and renaming
    "summary.json.tmp", "run.json.tmp", "status.json.tmp",
    # the lock of the directory's live writer (formation.results.owner.LOCK_NAME): never cleared here
    ".lock",
})


@contextlib.contextmanager
def atomic_file(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write, put in its place when the block ends: a reader (a panel
    reading run.json) sees the old or the new file. The temporary file never outlives the block, whatever
    ends it (a second Ctrl-C, a full disk)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json(path: Path, doc: dict[str, Any], *, indent: int = 2,
               default: Callable[[Any], Any] | None = None) -> None:
    """Write ``doc`` to ``path`` atomically (:func:`atomic_file`)."""
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=indent, default=default) + "\n")


def read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise OutDirError(f"{path}: cannot read it: {exc}") from exc
    if not isinstance(doc, dict):
        raise OutDirError(f"{path}: not a JSON object")
    return doc


def prepare_out_dir(out: Path, keep: frozenset[str] = frozenset()) -> None:
    """Make ``out`` ready for a new sim or run: create it, or clear what an earlier one wrote (but ``keep``).

    Raises
    ------
    OutDirError
        If ``out`` is a file, or holds anything that is not an output of this
        project (nothing is deleted then).
    formation.results.owner.DirBusy
        If another process holds ``out``'s lock (a live run; nothing is deleted). ``DIR/.lock`` itself
        is never cleared: the caller may hold it.
    """
    try:
        _prepare(out, keep)
    except OSError as exc:
        raise OutDirError(f"{out}: cannot use it as the output directory: {exc.strerror or exc}") from exc


def _prepare(out: Path, keep: frozenset[str]) -> None:
    if out.exists() and not out.is_dir():
        raise OutDirError(f"{out} is a file, not a directory")
    if out.is_dir():
        busy = holder(out)  # another process writes it (this one may hold it: it is about to write)
        if busy is not None:
            raise DirBusy(out, busy)
        foreign = sorted(p.name for p in out.iterdir() if p.name not in KNOWN_OUTPUTS)
        if foreign:
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            raise OutDirError(f"{out} holds files that formation did not write ({shown}); "
                              "give a new or empty --out directory")
        for p in out.iterdir():
            if p.name in keep or p.name == LOCK_NAME:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def write_scenario(out: Path, scenario: Scenario) -> None:
    """``DIR/scenario.toml``: the exact text the run or sim was given (for :func:`rebuild` and replays)."""
    if scenario.text:
        (out / "scenario.toml").write_text(scenario.text)


def incomplete_entry(cover: Coverage, records_missing: Iterable[str], n_steps: int) -> dict[str, Any] | None:
    """``summary.json``'s and ``run.json``'s ``incomplete`` entry: whose record is missing (``records_missing``,
    the orchestrator's, with every robot the recording holds no estimate of), whose ends early and where, and
    the robots the estimation error is over; None for a run whose records all came."""
    missing = list(dict.fromkeys([*records_missing, *(f"robot {i}" for i in cover.missing)]))
    if not missing and not cover.short:
        return None
    short = {f"robot {i}": s for i, s in cover.short.items()}
    notes = [f"{label}'s record missing" for label in missing if label not in short]
    notes += [f"{label}'s record ends at step {s} of {n_steps}" for label, s in short.items()]
    return {"records_missing": missing, "records_short": short, "estimation_over": cover.over,
            "note": "; ".join(notes)}


def incomplete_line(summary: dict[str, Any]) -> str | None:
    """``incomplete: robot 2's record missing (the estimation error is over robots 1, 3, 4)``, or None."""
    entry = summary.get("incomplete")
    if not isinstance(entry, dict):
        return None
    over = entry.get("estimation_over") or []
    return (f"incomplete: {entry.get('note')} (the estimation error is over robot{'s' if len(over) != 1 else ''} "
            f"{', '.join(map(str, over)) or 'none'})")


def partial_note(summary: dict[str, Any], run_info: dict[str, Any] | None) -> str | None:
    """What the figures of a run say in their titles: that it did not complete, that a record is missing or
    short (``incomplete``), that the machine did not keep up (``overloaded``); None for a complete run whose
    records all came and that kept its periods."""
    notes = []
    partial = summary.get("partial")
    if isinstance(partial, dict):
        state = (run_info or {}).get("state")
        how = ("a snapshot of the live run" if state == "snapshot"
               else "the run failed" if state == "failed" else "the run was interrupted")
        notes.append(f"{how} at step {partial.get('last_step')} of {partial.get('n_steps')}, "
                     f"t = {partial.get('t')} s: these figures end there")
    line = incomplete_line(summary)
    if line is not None:
        notes.append(line)
    over = summary.get("overloaded")
    if isinstance(over, dict) and isinstance(over.get("worst"), dict):
        notes.append(f"OVERLOADED: {100 * float(over.get('missed_share', 0.0)):.0f} % of the periods missed "
                     f"(worst {over['worst'].get('process')}): the machine did not keep up")
    return "; ".join(notes) or None


def write_fdi(out: Path, scenario: Scenario, events: list[FdiEvent],
              compensation: dict[int, list[float]]) -> dict[str, Any]:
    """``DIR/fdi.jsonl`` and the ``fdi`` entry of ``summary.json`` (:mod:`formation.results.detection`)."""
    from formation.results.detection import fdi_summary, write_fdi_jsonl

    write_fdi_jsonl(out / "fdi.jsonl", scenario, events)
    return fdi_summary(scenario, events, compensation)


def draw_figures(trace: Trace, out: Path, scenario: Scenario | None, tolerance: float | None, *,
                 fdi_events: list | None = None, note: str | None = None) -> list[Path]:
    from formation.results import figures

    windows = figure_windows(scenario) if scenario is not None else []
    recoveries = []
    if scenario is not None and scenario.n_agents == trace.x.shape[1]:
        from formation.results.recovery import window_report

        recoveries = [w["end"] + w["recovery_s"] for w in window_report(scenario, trace.t, trace.errors)
                      if w["recovery_s"] is not None]
    paths = figures.draw_all(trace, out, tolerance, windows=windows, recoveries=recoveries, note=note)
    if trace.fdi_z is not None and scenario is not None and scenario.fdi is not None:
        if fdi_events is None:
            fdi_events = read_fdi_jsonl(out / "fdi.jsonl")
        paths.append(figures.fig5_residuals(trace, out / FDI_FIGURE, scenario.fdi, fdi_events, windows=windows,
                                            note=note))
    res = scenario.resilience if scenario is not None else None
    if scenario is not None and res is not None and res.blocklist and scenario.n_agents == trace.x.shape[1]:
        paths.append(figures.fig6_accusations(trace, out / RESILIENCE_FIGURE, scenario,
                                              read_resilience_jsonl(out / "resilience.jsonl"), windows=windows,
                                              note=note))
    return paths


def _jsonl_events(path: Path, event: Callable[[dict[str, Any]], Any]) -> list:
    """``event(line)`` of every line of a JSON-lines file that makes one (none when the file is missing or
    unreadable; a malformed line is skipped)."""
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            out.append(event(json.loads(line)))
        except (ValueError, KeyError, TypeError, AttributeError):
            continue
    return out


def read_fdi_jsonl(path: Path) -> list:
    """The events of a ``fdi.jsonl`` (none when it is missing or unreadable: the figure then shows no marks)."""
    from agents.fdi import FdiEvent

    return _jsonl_events(path, lambda d: FdiEvent(int(d["step"]), int(d["robot"]), str(d["event"]), int(d["target"]),
                                                  float(d["z"]), float(d["residual"]), tuple(d.get("fhat", ()))))


def read_resilience_jsonl(path: Path) -> list:
    """The events of a ``resilience.jsonl`` as ``agents.accuse.AccuseEvent`` (none when it is missing or
    unreadable: the figure and the export then show no marks; a malformed line is skipped)."""
    from agents.accuse import AccuseEvent

    return _jsonl_events(path, lambda d: AccuseEvent(int(d["step"]), int(d["robot"]), str(d["event"]),
                                                     int(d["target"]), float(d.get("z", 0.0))))


def write_results(out: Path, scenario: Scenario, namespace: str, *, wall_time: float,
                  run_info: dict[str, Any], twin: Callable[[Scenario], FloatArray] | None, draw: bool = True,
                  partial: bool | None = False) -> tuple[dict[str, Any], dict[str, Any]]:
    """``trace.npz``, ``summary.json``, ``run.json`` and the figures from ``DIR/recording.mcap``.

    ``twin`` gives the formation error of the scenario's fault-free twin for the fault windows' extra
    formation error (:func:`formation.results.recovery.windows_entry`): the caller, above the simulator,
    hands in :func:`formation.sim.simulator.twin_formation`.

    With ``partial`` (an interrupted run; ``None``: whether the recording
    stops before the last step) the trace ends at the last step the recording
    holds and ``summary.json`` gets a ``partial`` entry saying how far the run
    got. A real-time run's ``run_info["overloaded"]`` (:func:`bus.overload.overload_entry`) goes into the
    summary, also when None (a run that kept its periods), and into the figures' titles. Returns the summary
    and the recording's statistics.

    A record missing (``run_info["records_missing"]``, or a robot the recording holds no estimate of) or
    cut short puts an ``incomplete`` entry (:func:`incomplete_entry`) into both files and the figures'
    titles; the estimation error is then over the robots whose estimates are there
    (:func:`formation.results.replay.read_run`).

    Raises
    ------
    OutDirError
        If a partial recording holds no step at all.
    """
    if not (out / "recording.mcap").is_file():
        raise OutDirError(f"{out}: no recording.mcap")
    trace, stats, fdi, cover = read_run(out / "recording.mcap", scenario, namespace, truncate=partial is not False)
    if partial is None:
        partial = stats["last_step"] < scenario.n_steps
    extra: dict[str, Any] = {}
    if partial:
        if stats["last_step"] < 0:
            raise OutDirError(f"{out}/recording.mcap holds no step of the run: nothing to rebuild")
        extra["partial"] = {"last_step": stats["last_step"], "n_steps": scenario.n_steps,
                            "t": on_grid(float(trace.t[-1]), scenario.dt)}
    missing = run_info.get("records_missing")
    incomplete = incomplete_entry(cover, missing if isinstance(missing, list) else [], scenario.n_steps)
    if incomplete is not None:
        extra["incomplete"] = incomplete
    trace.save(out / "trace.npz")
    res_events: list = []
    if fdi is not None:
        from formation.results.trace import RESILIENCE_EVENTS, resilience_entry, write_resilience_jsonl

        res_events = [e for e in fdi.events if e.event in RESILIENCE_EVENTS]
        if scenario.resilience is not None and scenario.resilience.blocklist:
            write_resilience_jsonl(out / "resilience.jsonl", scenario, res_events)
            extra["resilience"] = resilience_entry(scenario, res_events)
        if scenario.fdi is not None:
            fdi.events = [e for e in fdi.events if e.event not in RESILIENCE_EVENTS]
            extra["fdi"] = write_fdi(out, scenario, fdi.events, fdi.compensation)
    windows = windows_entry(scenario, trace.t, trace.errors, twin)
    if windows:
        extra["windows"] = windows
    if run_info.get("clock") == "real":
        extra["overloaded"] = run_info.get("overloaded")
    summ = scenario_summary(scenario, trace, wall_time, **extra)
    write_json(out / "summary.json", summ)
    write_json(out / "run.json", {**run_info, "recording": stats, "last_step": stats["last_step"],
                                  "completed": not partial, "incomplete": incomplete})
    if draw:
        draw_figures(trace, out, scenario, scenario.tolerance,
                     fdi_events=fdi.events if fdi is not None and scenario.fdi is not None else None,
                     note=partial_note(summ, run_info))
    return summ, stats


def merge_dir_records(out: Path, extra: Iterable[Path] = ()) -> list[str]:
    """``DIR/recording.mcap`` from every record in ``DIR/records`` (and ``extra`` files, copied there
    first); returns one line per record cut short (a killed process). Nothing to merge: nothing written."""
    from bus.records import RECORDS_DIR, merge_records, record_files

    records = out / RECORDS_DIR
    extra = [p for p in extra if p.resolve().parent != records.resolve()]
    for path in extra:  # all checked before any is copied: a bad one changes nothing
        try:
            with open(path, "rb") as f:
                head = f.read(len(MCAP_MAGIC))
        except OSError as exc:
            raise OutDirError(f"{path}: cannot read it ({exc.strerror or exc})") from exc
        if head != MCAP_MAGIC:
            raise OutDirError(f"{path}: not an MCAP file (it does not start with the MCAP magic); nothing merged")
        there = records / path.name
        if there.exists() and not filecmp.cmp(path, there, shallow=False):
            raise OutDirError(f"{there} exists and differs from {path}: move one of them aside (a record is "
                              "never overwritten); nothing merged")
    if extra:
        records.mkdir(exist_ok=True)
    for path in extra:
        shutil.copyfile(path, records / path.name)
    sources = record_files(records)
    if not sources:
        return []
    merged = merge_records(sources, out / "recording.mcap")
    return [f"{m.path.name} was cut short (its process was killed): merged up to its last whole message, "
            f"{m.messages} messages" for m in merged if m.truncated]


def load_dir_scenario(out: Path, run_info: dict[str, Any] | None = None) -> Scenario:
    """The scenario of a run or sim directory with every fault it applied: ``replay.toml``, else ``scenario.toml``."""
    path = out / "replay.toml"
    if not path.is_file():
        path = out / "scenario.toml"
    if not path.is_file():
        raise OutDirError(f"{out}: no scenario.toml (nor replay.toml)")
    robot = (run_info or {}).get("robot")
    return loads(path.read_text(), str(path), robot if robot in ("unicycle", "point") else None)


def rebuild(out: Path, draw: bool = True, merged: bool = False, *,
            twin: Callable[[Scenario], FloatArray] | None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Results of a run that never wrote them (interrupted, crashed, orchestrator killed).

    ``twin``: as for :func:`write_results`.

    Reads ``run.json`` (namespace, robot model), ``scenario.toml`` and
    whatever ``recording.mcap`` holds, also a file cut short without its
    summary section; with no ``recording.mcap`` (the orchestrator was killed
    before it merged), the records of ``DIR/records`` are merged first
    (``records_cut`` in the returned info: one line per record cut short).
    Returns the summary and the updated run info.

    Raises
    ------
    OutDirError
        If ``out`` is not a run directory, or the recording holds no step.
    """
    run_info = read_json(out / "run.json") if (out / "run.json").is_file() else None
    cut: list[str] = []
    if run_info is not None and not (out / "recording.mcap").is_file():
        cut = merge_dir_records(out)  # the orchestrator was killed before it merged the processes' records
    if run_info is None or not (out / "recording.mcap").is_file():
        raise OutDirError(f"{out}: no trace.npz, and no recording.mcap with run.json to rebuild it from "
                          "(is it a sim or run directory?)")
    scenario = load_dir_scenario(out, run_info)
    namespace = run_info.get("namespace")
    if not isinstance(namespace, str):
        raise OutDirError(f"{out}/run.json: no namespace")
    info = {**run_info, "rebuilt": True}
    if merged:  # `formation merge` brought in what the orchestrator could not fetch: what is still not there
        from bus.records import RECORDS_DIR, record_files

        before = info.get("records_missing")
        info["records_missing"] = [label for label in (before if isinstance(before, list) else [])
                                   if not record_files(out / RECORDS_DIR, _label_stem(str(label)))]
    if info.get("state") in ("running", None):
        info["state"] = "interrupted"  # the orchestrator never wrote its end
    summ, stats = write_results(out, scenario, namespace, wall_time=float(run_info.get("wall_time", 0.0)),
                                run_info=info, twin=twin, draw=draw, partial=None)
    return summ, {**info, "recording": stats, "last_step": stats["last_step"], "records_cut": cut}


def _label_stem(label: str) -> str:
    """A record's file stem from how a process is named (``robot 3`` -> ``agent-3``, ``world`` as it is)."""
    kind, _, rest = label.partition(" ")
    return f"agent-{rest}" if kind == "robot" and rest.isdigit() else label
