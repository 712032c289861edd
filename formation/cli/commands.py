"""The ``formation`` command line: ``check``, ``sim``, ``plot``, ``run``, and the processes ``agent`` and ``world``.

Floor 5 (the application). Every expected failure ends with one line naming
its cause (a click error, exit code 1 or 2); a traceback means a bug.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import click

from bus.net import MESH_MAX_ROBOTS, NetOptions, resolve_links, zenoh_options
from bus.node import clean_warnings
from experiment.scenario import Scenario, ScenarioError, describe_window, load
from formation.deploy.containers import FOXGLOVE_PORT, SWARM_PANEL_PORT
from topology.graph import Graph, ko_bound, satisfies_bound

if TYPE_CHECKING:
    from agents.fdi import FdiParams
    from bus.options import Clock
    from formation.results.owner import DirBusy
    from world.physics import RobotModel

SCENARIO = click.argument("scenario", required=False, default="paper")
#: ``formation run``'s exit status for a run that completed with a process's record missing (docs/outputs.md).
EXIT_INCOMPLETE = 3
FDI_ACTIONS = ("report", "exclude", "accommodate")
FDI_OPTION = click.option(
    "--fdi", type=click.Choice([*FDI_ACTIONS, "off"]), default=None,
    help="Fault detection and isolation in every robot, with this action (report: events only; exclude: the "
         "team drops the faulty robot and re-plans its formation; accommodate: a faulty robot compensates its "
         "own fault, one that cannot is excluded), from the scenario's [fdi] table or its defaults; off: none "
         "(default: as the scenario says; the built-in paper scenario reports).")

RESILIENCE_OPTION = click.option(
    "--resilience", type=click.Choice(["blocklist", "trimmed", "both", "off"]), default=None,
    help="Standing up to at most F robots that lie (docs/resilience.md): trimmed, the W-MSR observer; "
         "blocklist, accusations and a blocklist; both; off: neither (default: as the scenario's [resilience] "
         "table says, off without one; its other keys are kept).")


class _Main(click.Group):
    """The ``formation`` group: every command's warnings are printed by :func:`clean_warnings`."""

    def invoke(self, ctx: click.Context) -> Any:
        with clean_warnings():
            return super().invoke(ctx)


def _load(spec: str, robot: str | None = None, fdi: str | None = None, resilience: str | None = None,
          runs: bool = False) -> Scenario:
    """The scenario of a command, its flags applied; ``runs``: one that sim or run will run (every table runs
    beside every other: the blocklist beside ``[fdi]`` too, docs/resilience.md)."""
    try:
        sc = load(spec, robot=robot)
        sc = sc.with_fdi(fdi) if fdi is not None else sc
        sc = sc.with_resilience(resilience) if resilience is not None else sc
    except ScenarioError as exc:
        raise click.ClickException(str(exc)) from exc
    return sc


def _own(out: Path, command: str, *, reads_only: bool = False) -> None:
    """Hold OUT's lock until the command ends (:mod:`formation.results.owner`): a directory another process
    writes (a live run) is refused in one line naming it. ``reads_only``: only that check (nothing is
    written into OUT, which may be read-only)."""
    from formation.results.owner import DirBusy, hold, holder
    from formation.results.rundir import OutDirError

    try:
        if reads_only:
            busy = holder(out)
            if busy is not None:
                raise DirBusy(out, busy, command)
            return
        click.get_current_context().with_resource(hold(out, command))
    except OutDirError as exc:
        raise click.ClickException(str(exc)) from exc


def _prepare(out: Path, sc: Scenario) -> None:
    from formation.results.rundir import OutDirError, prepare_out_dir, write_scenario

    _own(out, "sim")  # held while the sim writes: two sims into one directory are one too many
    try:
        prepare_out_dir(out)
    except OutDirError as exc:
        raise click.ClickException(str(exc)) from exc
    write_scenario(out, sc)


@click.group(cls=_Main, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="zenoh-formation", prog_name="formation")
def main() -> None:
    """zenoh-formation: decentralized observer-controller for multi-robot centroid and formation tracking.

    SCENARIO is a built-in name ("paper", the default) or a TOML file.
    """


@main.command()
@SCENARIO
@FDI_OPTION
@RESILIENCE_OPTION
@click.option("--seeds", type=click.IntRange(min=1), default=3, show_default=True,
              help="With fault detection: fault-free reference simulations to judge its thresholds by.")
def check(scenario: str, fdi: str | None, resilience: str | None, seeds: int) -> None:
    """The graph in force in every window of the schedule (switches and link faults): the paper's
    conditions (Remark 6.1), lambda_m, the bound (33); with fault detection, its settings and how far
    fault-free runs stay below its thresholds; with resilience, the graph's r-robustness and whether it
    stays connected without any F robots."""
    sc = _load(scenario, fdi=fdi, resilience=resilience)
    g = sc.gains
    click.echo(f"scenario {sc.name}: N = {sc.n_agents}, n = {sc.dim}, "
               f"ko = {g.ko:g}, k1c = {g.k1c:g}, k2c = {g.k2c:g}; {sc.n_steps} steps of {sc.dt:g} s")
    windows = sc.windows()
    for start, end, state in windows:
        up, graph = state.up_graph()
        if graph is None:
            click.echo(f"\n{describe_window(start, end, state, sc.duration)}: no robot is up")
            continue
        lam = graph.lambda_m()
        bound = ko_bound(lam, len(up), g.k1c, g.k2c)
        among = "" if len(up) == sc.n_agents else f" among the {len(up)} robots up"
        click.echo(f"\n{describe_window(start, end, state, sc.duration)}: {len(graph.edges)} edges{among}")
        if graph.directed:
            click.echo(f"  strongly connected: {graph.is_strongly_connected()}")
            click.echo(f"  balanced:           {graph.is_balanced()}")
        else:
            click.echo(f"  connected:          {graph.is_connected()}")
        bad = graph.violations()
        click.echo("  paper's condition:  " + ("holds" if not bad else
                                              f"BROKEN ({', '.join(bad)}; Remark 6.1)"))
        click.echo(f"  lambda_m:           {lam:.6g}")
        if lam > 0:
            click.echo(f"  bound (33):         ko > {bound:.6g}  -> ko = {g.ko:g} "
                       + ("meets it" if satisfies_bound(g.ko, lam, len(up), g.k1c, g.k2c)
                          else "does not meet it (the bound is sufficient, not necessary)"))
        else:
            click.echo("  bound (33):         none (lambda_m <= 0: the Lyapunov argument does not apply)")
        click.echo(f"  slowest decay rate of the estimation error: {graph.slowest_decay_rate(g.ko):.6g} 1/s")
        _check_resilience(sc, graph)
    n_faults, n_switches, n_crashes = len(sc.schedule.faults), len(sc.schedule.switches), len(sc.schedule.crashes)
    if n_faults or n_switches or n_crashes:
        click.echo(f"\n{n_switches} topology switch(es), {n_faults} link fault(s), {n_crashes} crash(es): "
                   f"{len(windows)} window(s)")
    _list_fault_windows(sc)
    _check_fdi(sc, seeds)


def _check_resilience(sc: Scenario, graph: Graph) -> None:
    """Per window, with ``[resilience]``: the graph's r, the trimmed observer's condition ((2F+1)-robust)
    and the blocklist's (connected without any F robots); ``topology.robustness``."""
    from topology.robustness import MAX_EXACT, connected_without_any, robustness

    res = sc.resilience
    if res is None:
        return
    f = res.f
    if graph.n_agents <= MAX_EXACT:
        r = robustness(graph)
        click.echo(f"  r-robustness:       {r} (exact)")
        if res.trimmed:
            click.echo(f"  trimmed (F = {f}):    {2 * f + 1}-robust " + (
                "holds" if r >= 2 * f + 1 else "does NOT hold (W-MSR's guarantee needs it)"))
    else:
        click.echo(f"  r-robustness:       not computed (more than {MAX_EXACT} robots: 2^N sets)")
    if res.blocklist:
        try:
            ok, cut = connected_without_any(graph, f)
        except ValueError as exc:
            click.echo(f"  blocklist (F = {f}):  not checked ({exc})")
            return
        where = "" if ok or not cut else f" (without robot{'s' if len(cut) > 1 else ''} {', '.join(map(str, cut))})"
        click.echo(f"  blocklist (F = {f}):  connected without any {f} robot{'s' if f != 1 else ''}: "
                   + ("yes" if ok else f"NO{where}"))


def _list_fault_windows(sc: Scenario) -> None:
    """Every fault window of the schedule, with its kind (the ones ``summary.json``'s ``windows`` reports on)."""
    from formation.results.recovery import fault_windows

    rows = fault_windows(sc)
    if not rows:
        return
    click.echo(f"\nfault windows ({len(rows)}):")
    what = {"faults": "link", "crashes": "robot", "actuator_faults": "robot", "robot_faults": "robot"}
    for w in rows:
        targets = (f"[{', '.join(map(str, w['targets']))}]" if w["table"] == "faults"
                   else ", ".join(map(str, w["targets"])))
        until = "the end" if w["end"] is None else f"{w['end']:g} s"
        table = {"actuator_faults": "actuator ", "robot_faults": ""}.get(w["table"], "")
        click.echo(f"  {w['start']:g} s to {until}: {what[w['table']]} {targets} {table}{w['kind']}")


def _fdi_settings(sc: Scenario, p: FdiParams) -> str:
    from agents.fdi import diameter_steps

    return (f"action {p.action}; filter {p.filter:g} s; thresholds own {p.threshold_own:g} m/s, others "
            f"{p.threshold_other:g} m/s; persistence {p.persistence} steps ({p.persistence * sc.dt:g} s); "
            f"dominance {p.dominance:g}; armed {p.arm_after:g} s after the start and after every restart; "
            f"horizon {p.horizon} steps ({p.horizon * sc.dt:g} s; the graphs' diameter is "
            f"{diameter_steps(sc.schedule)} hops)"
            + (f"; give up after {p.give_up:g} s, compensation gain {p.compensation_gain:g} 1/s, at most "
               f"{p.max_compensation:g} m/s" if p.action == "accommodate" else ""))


def _check_fdi(sc: Scenario, seeds: int) -> None:
    if sc.fdi is None:
        click.echo("\nfault detection: off (an [fdi] table in the scenario, or --fdi ACTION, turns it on)")
        return
    from formation.studies.calibrate import reference_floors

    click.echo(f"\nfault detection ([fdi]): {_fdi_settings(sc, sc.fdi)}")
    rep = reference_floors(sc, [sc.seed + k for k in range(seeds)])
    seeds_text = ", ".join(str(sc.seed + k) for k in range(seeds))
    click.echo(f"  fault-free reference simulations (actuator faults, robot faults and crashes removed; seeds "
               f"{seeds_text}): after arming, the largest filtered residual is {rep.own_max:.3g} m/s on a robot's "
               f"own block and {rep.other_max:.3g} m/s on the others; the largest z is {rep.z_max:.3g} "
               + (f"(thresholds {rep.margin:.2f} x above it)" if rep.z_max < 1 else "(above the threshold)"))
    for seed, iso in rep.isolations:
        shown = "; ".join(f"robot {o} isolates robot {t} at step {k} (t = {k * sc.dt:.2f} s)" for o, t, k in iso[:5])
        more = f" and {len(iso) - 5} more" if len(iso) > 5 else ""
        click.secho(f"warning: a fault-free run (seed {seed}) would isolate: {shown}{more}; raise the thresholds "
                    "or arm_after (`formation calibrate` suggests them)", fg="yellow", err=True)


@main.command()
@SCENARIO
@click.option("--out", "out", type=click.Path(path_type=Path), default=Path("runs/sim"), show_default=True,
              help="Output directory: created, or cleared if it holds an earlier sim or run.")
@click.option("--centralized", is_flag=True, help="Run the centralized baseline (7)-(8) instead.")
@FDI_OPTION
@RESILIENCE_OPTION
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
def sim(scenario: str, out: Path, centralized: bool, fdi: str | None, resilience: str | None,
        no_figures: bool) -> None:
    """Run the reference simulator; write summary.json, trace.npz and the figures."""
    from formation.progress import Progress
    from formation.results.rundir import draw_figures, write_json
    from formation.sim.simulator import run_all

    sc = _load(scenario, fdi=fdi, resilience=resilience, runs=not centralized)
    if centralized and sc.fdi is not None:
        if fdi is not None:  # asked for on the command line: the two contradict each other
            raise click.UsageError("--centralized runs no observer, so there is nothing to detect faults with; "
                                   "drop --fdi")
        # the scenario's [fdi] table (the built-in one has it): the baseline simply runs without it
        click.echo("--centralized: fault detection off (the baseline runs no observer; the scenario's [fdi] "
                   "table is left out)", err=True)
        sc = sc.with_fdi("off")
    _prepare(out, sc)
    try:
        with Progress(f"sim {sc.name}", sc.n_steps) as bar:
            trace, summ, detector, blk = run_all(sc, centralized=centralized, progress=bar.update)
    except KeyboardInterrupt:
        click.echo(f"interrupted after {bar.done} of {sc.n_steps} steps: nothing written", err=True)
        sys.exit(130)
    trace.save(out / "trace.npz")
    write_json(out / "summary.json", summ)
    events = None
    if detector is not None:
        from formation.results.detection import write_fdi_jsonl

        events = detector.events
        write_fdi_jsonl(out / "fdi.jsonl", sc, events)
    if blk is not None:
        from formation.results.trace import write_resilience_jsonl

        write_resilience_jsonl(out / "resilience.jsonl", sc, blk.events)
    if not no_figures:
        draw_figures(trace, out, sc, sc.tolerance, fdi_events=events)
    _print_summary(summ, out, figures=not no_figures)


def _print_summary(summ: dict[str, Any], out: Path, figures: bool, foxglove: bool = False) -> None:
    f, s = summ["final"], summ["settling_time"]

    def fmt(v: float | None) -> str:
        return "never" if v is None else f"{v:g} s"

    def err(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3g} m"

    click.echo(f"final errors: estimation {err(f['estimation_error'])}, "
               f"centroid {err(f['centroid_error'])}, formation {err(f['formation_error'])}")
    click.echo(f"settled below {summ['tolerance']:g} m: estimation {fmt(s['estimation'])}, "
               f"centroid {fmt(s['centroid'])}, formation {fmt(s['formation'])}")
    if summ.get("fdi") is not None:
        click.echo(_fdi_line(summ["fdi"], summ["dt"]))
    res = summ.get("resilience")
    if isinstance(res, dict):
        listed = "; ".join(f"robot {v} blocklisted at step {k} (t = {k * summ['dt']:.2f} s)"
                           for v, k in res.get("blocklisted", {}).items()) or "nobody blocklisted"
        wrong = res.get("false_blocklisted") or []
        click.echo(f"resilience ({res.get('mode')}, F = {res.get('f')}): {len(res.get('accusations', []))} "
                   f"accusations; {listed}"
                   + (f"; HONEST robots blocklisted: {wrong}" if wrong else "")
                   + " (resilience.jsonl)")
    what = ["summary.json", "trace.npz", *(["figures"] if figures else []),
            *(["foxglove.mcap (open it in Foxglove)"] if foxglove else [])]
    click.echo(f"wrote {', '.join(what[:-1])} and {what[-1]} to {out} ({summ['wall_time']:.2f} s)")
    incomplete = summ.get("incomplete")
    if isinstance(incomplete, dict):  # the last line: a record missing or short is never taken for a whole run
        from formation.results.rundir import incomplete_line

        fix = (f"; `formation merge {out} FILE...` with the missing records completes them"
               if incomplete.get("records_missing") else "")
        click.echo(f"{incomplete_line(summ)}{fix}")


def _fdi_line(fdi: dict, dt: float) -> str:
    """``fdi (exclude): robot 3 isolated by 1, 2, 4, 5 (first at 19.6 s); robot 3 excluded from 20.4 s``."""
    by: dict[int, list[int]] = {}
    first: dict[int, int] = {}
    for observer, target, step in fdi["isolations"]:
        by.setdefault(target, []).append(observer)
        first.setdefault(target, step)
    parts = [f"robot {t} isolated by {', '.join(map(str, sorted(set(o))))} (first at {first[t] * dt:.2f} s)"
             for t, o in sorted(by.items())] or ["nobody isolated"]
    parts += [f"robot {t} excluded from {s * dt:.2f} s" for t, s in fdi["excluded"].items()]
    parts += [f"robot {t} recovered" for t in fdi["recovered"]]
    parts += [f"robot {r} compensates {', '.join(f'{v:.4f}' for v in c)} m/s" for r, c in fdi["compensation"].items()]
    if fdi["false_isolations"]:
        parts.append(f"{len(fdi['false_isolations'])} isolation(s) no actuator fault explains")
    return f"fdi ({fdi['action']}): " + "; ".join(parts)


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--into", "into", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="A live run only: where its snapshot goes (default: a new directory in the temporary "
                   "directory, named in the line printed).")
def plot(run_dir: Path, into: Path | None) -> None:
    """Redraw the figures of a `formation sim` or `formation run` directory.

    A run that never wrote its results (interrupted, crashed, orchestrator
    killed) gets them rebuilt from whatever its recording.mcap holds. A run
    still going is left untouched: a snapshot of what it has recorded so far
    is drawn into another directory (--into).
    """
    from formation.results.owner import DirBusy, hold
    from formation.results.rundir import OutDirError, draw_figures, load_dir_scenario, partial_note, read_json, rebuild
    from formation.results.trace import Trace
    from formation.sim.simulator import twin_formation

    try:
        click.get_current_context().with_resource(hold(run_dir, "plot"))
    except DirBusy as busy:
        _plot_live(run_dir, into, busy)
        return
    except OutDirError as exc:
        raise click.ClickException(str(exc)) from exc

    trace_path = run_dir / "trace.npz"
    try:
        if not trace_path.is_file():
            summ, info = rebuild(run_dir, twin=twin_formation)
            n_steps = info.get("n_steps", "?")
            how = (f"reached step {info['last_step']} of {n_steps}" if "partial" in summ
                   else f"complete, {n_steps} steps")
            for line in info.get("records_cut", ()):
                click.echo(line)
            cut = "; the recording was cut short" if info["recording"].get("truncated") else ""
            click.echo(f"rebuilt trace.npz, summary.json and figures from {run_dir / 'recording.mcap'} "
                       f"(the run {how}{cut})")
            _say_incomplete(summ)
            return
        run_info = read_json(run_dir / "run.json") if (run_dir / "run.json").is_file() else None
        sc = load_dir_scenario(run_dir, run_info) if (run_dir / "scenario.toml").is_file() else None
        summ = read_json(run_dir / "summary.json") if (run_dir / "summary.json").is_file() else {}
        tol = sc.tolerance if sc is not None else summ.get("tolerance")
        for p in draw_figures(Trace.load(trace_path), run_dir, sc, tol, note=partial_note(summ, run_info)):
            click.echo(p)
    except (OutDirError, ScenarioError) as exc:
        raise click.ClickException(str(exc)) from exc


def _plot_live(run_dir: Path, into: Path | None, busy: DirBusy) -> None:
    """``formation plot`` on a live run: a snapshot drawn elsewhere (:func:`formation.results.owner.snapshot`)."""
    import shutil
    import tempfile

    from formation.results.owner import describe
    from formation.results.peek import snapshot
    from formation.results.rundir import OutDirError
    from formation.sim.simulator import twin_formation

    who = (f"orchestrator pid {busy.pid}" if busy.holder.get("command") == "run" and busy.pid is not None
           else describe(busy.holder))
    if busy.holder.get("command") != "run":
        raise click.ClickException(f"{run_dir} is live ({who}): no snapshot drawn (only a run records as it goes; "
                                   "the others write at their end); its files are untouched")
    made = into is None
    target = Path(tempfile.mkdtemp(prefix=f"{run_dir.resolve().name}-peek-")) if into is None else into
    try:
        _summ, info = snapshot(run_dir, target, twin=twin_formation)
    except (OutDirError, ScenarioError) as exc:
        if made:
            shutil.rmtree(target, ignore_errors=True)
        raise click.ClickException(f"{run_dir} is live ({who}): no snapshot drawn ({exc}); the run's files "
                                   "are untouched") from exc
    click.echo(f"{run_dir} is live ({who}): drew a snapshot from step {info['last_step']} of "
               f"{info.get('n_steps', '?')} into {target}; the run's files are untouched")


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("files", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
def merge(run_dir: Path, files: tuple[Path, ...]) -> None:
    """Merge a run's records into RUN_DIR/recording.mcap and rebuild its results.

    Every process of a run writes what it publishes to its own record; the
    orchestrator merges RUN_DIR/records at the end. FILES are records it could
    not fetch (their host was gone): copy each from where its process ran (its
    --record-dir, else formation-records/ in that host's temporary directory)
    and name it here; it is copied into RUN_DIR/records and merged with the others.
    """
    from bus.recording import InvalidRecordingError
    from bus.records import is_record_name, record_files
    from formation.results.rundir import OutDirError, merge_dir_records, rebuild
    from formation.sim.simulator import twin_formation

    _own(run_dir, "merge")  # never into a live run: its orchestrator merges and rebuilds it at its end
    for path in files:
        if not is_record_name(path.name):
            raise click.BadParameter(f"{path.name} is not a record's name (world.mcap, agent-3.mcap, "
                                     "agent-3.1.mcap, orchestrator.mcap)", param_hint="FILES")
    try:
        cut = merge_dir_records(run_dir, files)
        if not (run_dir / "recording.mcap").is_file():
            raise click.ClickException(f"{run_dir}/records holds no record and no FILES were given: nothing to merge")
        for line in cut:
            click.echo(line)
        summ, info = rebuild(run_dir, merged=True, twin=twin_formation)
    except (InvalidRecordingError, OutDirError) as exc:
        raise click.ClickException(str(exc)) from exc
    how = f"reached step {info['last_step']}" if "partial" in summ else "complete"
    click.echo(f"merged {len(record_files(run_dir / 'records'))} records into {run_dir / 'recording.mcap'} and "
               f"rebuilt trace.npz, summary.json and figures (the run {how})")
    _say_incomplete(summ)


def _say_incomplete(summ: dict[str, Any]) -> None:
    """The ``incomplete: ...`` line of rebuilt results whose records are not all there (nothing otherwise)."""
    from formation.results.rundir import incomplete_line

    line = incomplete_line(summ)
    if line is not None:
        click.echo(line)


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", "out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The file to write (default RUN_DIR/foxglove.mcap).")
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also draw the 3-D scene seen from above at three instants, read back from the file, "
                   "to this PNG (what Foxglove shows, without Foxglove).")
def export(run_dir: Path, out: Path | None, png: Path | None) -> None:
    """Write a run's or a sim's channels as Foxglove decodes them (3-D scene, errors, faults) to an MCAP file.

    Open the file in Foxglove with docs/foxglove-layout.json. Every channel has
    a schema (protobuf foxglove.* messages, or JSON with a JSON schema), and
    every message is decoded back before the command says it is done.
    """
    from formation.foxglove.export import check
    from formation.foxglove.export import export as export_run
    from formation.results.rundir import OutDirError

    # never from a live run, whatever --out: it has no trace.npz until its end, and its files change while read
    _own(run_dir, "export", reads_only=out is not None and run_dir.resolve() not in out.resolve().parents)
    try:
        path = export_run(run_dir, out)
        counts = check(path)
    except (OutDirError, ScenarioError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {path}: {sum(counts.values())} messages on {len(counts)} channels, every one decoded "
               "with its schema")
    if png is not None:
        from formation.foxglove.export import draw_scene, fault_instants
        from formation.results.rundir import load_dir_scenario, read_json

        try:
            info = read_json(run_dir / "run.json") if (run_dir / "run.json").is_file() else None
            around = fault_instants(load_dir_scenario(run_dir, info))  # a run with faults: before, during, after
        except (OutDirError, ScenarioError) as exc:
            raise click.ClickException(str(exc)) from exc
        times, captions = around if around is not None else (None, None)
        click.echo(f"wrote {draw_scene(path, png, title=run_dir.resolve().name, times_s=times, captions=captions)}")


def _check_authenticated(sc: Scenario, secure: bool) -> None:
    """The simulator's ``[resilience] authenticated`` and the run's ``--secure`` must agree where it matters: the
    robots of a secure run refuse forged accusations, those of a run without it cannot check one, and
    ``formation sim DIR/replay.toml`` must do what the run did."""
    res = sc.resilience
    if res is None or not res.blocklist:
        return
    if res.authenticated and not secure:
        raise click.ClickException("'resilience.authenticated' is what --secure gives (signed accusations): run with "
                                   "--secure DIR (see `formation certs`), or drop the key")
    if secure and not res.authenticated:
        for f in sc.robot_faults:
            if f.kind == "lie" and (f.forge or f.forge_fdi):
                what = "accusations" if f.forge else "FDI announcements"
                key = "forge" if f.forge else "forge_fdi"
                raise click.ClickException(
                    f"under --secure the robots refuse the forged {what} of this scenario's lie "
                    f"(robot_faults[].{key}), which `formation sim` takes without [resilience] "
                    "authenticated = true: add that key so that the run and its replay agree")


@main.command("run")
@SCENARIO
@click.option("--out", "out", type=click.Path(path_type=Path), default=Path("runs/latest"),
              show_default=True, help="Output directory: created, or cleared if it holds an earlier sim or run.")
@click.option("--clock", type=click.Choice(["sim", "real"]), default="real", show_default=True,
              help="sim: lockstep, deterministic; real: wall-clock fixed-rate loops.")
@click.option("--robot", type=click.Choice(["unicycle", "point"]), default=None,
              help="Robot model (default: the scenario's [world] robot).")
@click.option("--step-timeout", type=click.FloatRange(min=0.0, min_open=True), default=2.0, show_default=True,
              help="Lockstep: a wait for a step's messages longer than this is said in the log (a hold: the "
                   "team waits for a process cut off, however long) [s].")
@click.option("--max-age", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Real time: staleness limit of estimates [s] (default 3 dt).")
@click.option("--startup-timeout", type=click.FloatRange(min=0.0, min_open=True), default=30.0,
              show_default=True,
              help="Longest wait for the next process to come alive and get ready, counted from the last "
                   "one that did (not from the launch: 100 robots on 2 cores start without it) [s]; the "
                   "error names the ones missing.")
@click.option("--links", type=click.Choice(["auto", "mesh", "neighbours"]), default="auto", show_default=True,
              help="mesh: gossip links every pair of processes (any peer joining at the orchestrator's "
                   "endpoint reaches every robot); neighbours: each robot links only to the orchestrator, "
                   "the world and its neighbours, gossip off (scales further); auto: mesh up to "
                   f"{MESH_MAX_ROBOTS} robots, neighbours above (a mesh of 60 robots did not start on 2 cores: "
                   "links lost while the processes started were not dialled again in time).")
@click.option("--restart", "restart", type=click.Choice(["never", "on-failure"]), default="never",
              show_default=True,
              help="on-failure: a robot process that dies on its own (kill -9 from outside, an exception) is "
                   "restarted warm and the run goes on; never: it fails the run.")
@click.option("--max-restarts", type=click.IntRange(min=0), default=3, show_default=True,
              help="With --restart on-failure: restarts per robot at most.")
@click.option("--spawn", type=click.Choice(["local", "none"]), default="local", show_default=True,
              help="local: spawn the world and the robots here; none: spawn nothing, serve the scenario and wait "
                   "for them to come from any host (it prints the command for each).")
@click.option("--log-file", type=click.Path(dir_okay=False), default=None,
              help="Also write the orchestrator's log to this file (in a container: beside the results).")
@click.option("--foxglove", "foxglove", default=None, metavar="[HOST:]PORT", is_flag=False,
              flag_value=f"127.0.0.1:{FOXGLOVE_PORT}",
              help=f"Serve a live Foxglove WebSocket view of the run (default 127.0.0.1:{FOXGLOVE_PORT} when given "
                   "alone).")
@FDI_OPTION
@RESILIENCE_OPTION
@click.option("--orphan-timeout", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="How long a process cut off from the others waits for them [s]: a process with no parent "
                   "leaves once the orchestrator has been out of sight this long, and the run fails once no tick "
                   "has come for this long (default: the time left in the scenario + 60 s, so a partition never "
                   "ends the run).")
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
@click.option("--no-export", is_flag=True,
              help="Skip DIR/foxglove.mcap (the run as Foxglove decodes it; `formation export DIR` writes it later).")
@click.option("--allow-incomplete", is_flag=True,
              help=f"Exit 0 for a completed run although a process's record is missing (it could not be fetched); "
                   f"without it such a run writes everything, says so and exits {EXIT_INCOMPLETE}.")
@zenoh_options
def run_cmd(scenario: str, out: Path, clock: Clock, robot: RobotModel | None,
            step_timeout: float, max_age: float | None, startup_timeout: float,
            links: Literal["auto", "mesh", "neighbours"],
            restart: Literal["never", "on-failure"], max_restarts: int, spawn: Literal["local", "none"],
            log_file: str | None, foxglove: str | None, fdi: Literal["report", "exclude", "accommodate", "off"] | None,
            resilience: Literal["blocklist", "trimmed", "both", "off"] | None,
            orphan_timeout: float | None, no_figures: bool, no_export: bool, allow_incomplete: bool,
            **net_kwargs: object) -> None:
    """Run SCENARIO as a distributed system: a world process and one process per robot over Zenoh."""
    from bus.node import tee_stderr

    tee_stderr(log_file)
    from formation.progress import Progress
    from formation.results.rundir import OutDirError
    from formation.runtime.orchestrator import RunError, RunOptions, describe_partial, run

    sc = _load(scenario, robot, fdi, resilience, runs=True)  # scenario errors and topology warnings before spawning
    _check_authenticated(sc, secure=net_kwargs.get("secure") is not None)
    opts = RunOptions(clock=clock, robot=robot, step_timeout=step_timeout, startup_timeout=startup_timeout,
                      max_age=max_age, figures=not no_figures, links=resolve_links(links, sc.n_agents), restart=restart,
                      max_restarts=max_restarts, spawn=spawn, foxglove=_host_port(foxglove), fdi=fdi,
                      resilience=resilience,
                      orphan_timeout=orphan_timeout, export=not no_export)
    bar = Progress(f"run ({clock} clock)")

    def progress(done: int, total: int) -> None:
        bar.set_total(total)
        bar.update(done)

    try:
        orch = run(scenario, out, opts, NetOptions.from_click(net_kwargs), progress)
    except OutDirError as exc:
        bar.close()
        raise click.ClickException(str(exc)) from exc
    except RunError as exc:
        bar.close()
        click.echo(f"Error: {exc}", err=True)
        click.echo(f"the run failed; {describe_partial(exc.orchestrator)}", err=True)  # type: ignore[attr-defined]
        sys.exit(1)
    except (KeyboardInterrupt, SystemExit) as exc:
        bar.close()
        stopped = getattr(exc, "orchestrator", None)
        what = f"; {describe_partial(stopped)}" if stopped is not None and stopped.outcome is not None else ""
        click.echo(f"interrupted: every process stopped, recording closed{what}", err=True)
        sys.exit(130 if isinstance(exc, KeyboardInterrupt) else exc.code)
    # The orchestrator takes one tick per pass and stops at the robots' done tokens: the last tick (or a few)
    # may still be queued then (a --fdi exclude run ended at 1199/1200). The recording has the last step.
    outcome = orch.outcome
    assert outcome is not None and outcome.summary is not None  # run() returns only once a run's results are written
    bar.update(max(outcome.last_step - bar.done, 0))
    bar.close()
    _print_summary(outcome.summary, out, figures=not no_figures,
                   foxglove=(out / "foxglove.mcap").is_file() and not no_export)
    incomplete = outcome.summary.get("incomplete")
    if isinstance(incomplete, dict) and incomplete.get("records_missing") and not allow_incomplete:
        click.echo(f"exit status {EXIT_INCOMPLETE}: the run completed but {incomplete.get('note')} "
                   "(--allow-incomplete exits 0)", err=True)
        sys.exit(EXIT_INCOMPLETE)  # a script or CI never takes it for a clean result


@main.command()
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
@SCENARIO
@click.option("--host", "hosts", multiple=True, metavar="NAME",
              help="Also name this host in every certificate (repeatable): a container's or machine's name.")
@click.option("--days", type=click.IntRange(min=1), default=365, show_default=True,
              help="How long the certificates are valid.")
@click.option("--force", is_flag=True, help="Mint new identities over the files of an earlier run of this command.")
@click.option("--ca-key", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also keep the CA's private key in this file (mode 0600), outside DIR: by default it is "
                   "thrown away, so no identity can be added later.")
@click.option("--show-acl", "show_acl", metavar="IDENTITY", default=None,
              help="Print the access-control list that IDENTITY's process builds for SCENARIO "
                   "(JSON, Zenoh's access_control section), and write nothing.")
@click.option("--namespace", default="formation", show_default=True, help="The run's namespace (for --show-acl).")
def certs(directory: Path, scenario: str, hosts: tuple[str, ...], days: int, force: bool, ca_key: Path | None,
          show_acl: str | None, namespace: str) -> None:
    """Mint the identities of a secure run of SCENARIO into DIRECTORY: a CA and a key and certificate each.

    DIRECTORY/ca.pem, and DIRECTORY/NAME.pem + NAME.key for orchestrator,
    world, agent-1 .. agent-N, panel (may inject faults) and observer (may only
    read). Keys are written with mode 0600. Then: `formation run --secure
    DIRECTORY` (and `--secure` on every process started by hand).
    """
    from bus import security
    from bus.keys import validate_namespace

    sc = _load(scenario)
    if show_acl is not None:
        try:
            validate_namespace(namespace)
            doc = security.acl(show_acl, namespace, security.receivers(sc))
        except (ValueError, security.SecurityError) as exc:
            raise click.BadParameter(str(exc), param_hint="--show-acl/--namespace") from None
        click.echo(json.dumps(doc, indent=2))
        return
    from formation.deploy.certs import CertError, mint, unignored_in_git

    try:
        minted = mint(directory, sc.n_agents, hosts=hosts, days=days, force=force, ca_key=ca_key)
    except CertError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {directory}: ca.pem and {len(minted.names)} identities ({', '.join(minted.names)}), "
               f"valid until {minted.not_after:%Y-%m-%d}")
    exposed = unignored_in_git([*(directory / f"{name}.key" for name in minted.names),
                                *([ca_key] if ca_key is not None else [])])
    if exposed is not None:
        tree, keys_shown = exposed
        where = directory if any(p.parent == directory.resolve() for p in keys_shown) else keys_shown[0]
        click.secho(f"warning: {where} is in the git work tree {tree} and git does not ignore it: its private "
                    f"keys would show in `git status` (add it to {tree / '.gitignore'})", fg="yellow", err=True)


@main.command()
@click.option("--base", default=None, metavar="IMAGE",
              help="Base image with Python 3.11 and venv (default: a Debian bookworm image made here with "
                   "debootstrap, unless one is present or a registry answers).")
@click.option("--tag", default="zenoh-formation:latest", show_default=True, help="The image's tag.")
def image(base: str | None, tag: str) -> None:
    """Build the one image of every role (orchestrator, world, robot, panel) with no registry needed."""
    from formation.deploy.containers import ContainerError, build_image

    try:
        built = build_image(base, tag, log=lambda line: click.echo(line, err=True))
    except ContainerError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"built {built}")


@main.command()
@SCENARIO
@click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Host directory for the results and every container's log.")
@click.option("--clock", type=click.Choice(["sim", "real"]), default="real", show_default=True,
              help="sim: lockstep, deterministic; real: the wall clock (as `formation run`).")
@click.option("--robot", type=click.Choice(["unicycle", "point"]), default=None,
              help="Robot model (default: the scenario's [world] robot).")
@click.option("--namespace", default="formation", show_default=True, help="Prefix of every Zenoh key of the run.")
@click.option("--image", "image_tag", default="zenoh-formation:latest", show_default=True,
              help="The image every service runs (built by `formation image`).")
@click.option("-o", "output", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the compose file here (default: standard output).")
@click.option("--secure", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              metavar="DIR", help="A `formation certs` directory: mounted read-only in every container, every "
                                  "process in secure mode (mutual TLS, its own access-control list).")
@click.option("--foxglove", type=click.IntRange(1, 65535), default=None, metavar="PORT",
              help="Serve the live Foxglove view from the orchestrator's container, published on the host at "
                   "127.0.0.1:PORT.")
@click.option("--no-figures", is_flag=True, help="The orchestrator skips the PNG figures (`formation plot OUT` "
                                                 "draws them later).")
@click.option("--no-export", is_flag=True, help="The orchestrator skips OUT/foxglove.mcap (`formation export OUT` "
                                                "writes it later).")
@click.option("--swarm", is_flag=True, help="A stack file for `docker stack deploy` instead: an overlay network, "
                                            "services placed by node labels, no restart policy (README, "
                                            "\"A Docker swarm\").")
@click.option("--panel-port", type=click.IntRange(1, 65535), default=SWARM_PANEL_PORT, show_default=True,
              help="With --swarm: the port the orchestrator publishes its Zenoh endpoint on, on its node.")
def compose(scenario: str, out: Path, clock: str, robot: str | None, namespace: str, image_tag: str,
            output: Path | None, secure: Path | None, foxglove: int | None, no_figures: bool,
            no_export: bool, swarm: bool, panel_port: int) -> None:
    """A compose file that runs SCENARIO as separate containers: the orchestrator (--spawn none), the world,
    one robot per container, and the panel under the `panel` profile.

    `docker-compose up` (or `docker compose up`) then writes summary.json,
    trace.npz, recording.mcap, figures and every container's log to OUT on the
    host; every container leaves by itself once the orchestrator has written the
    results. (Not --abort-on-container-exit: a robot container killed on purpose
    would end the whole run.)
    """
    from formation.deploy.containers import compose_file_text

    sc = _load(scenario, robot)
    if swarm and secure is not None:
        raise click.BadParameter("a swarm stack has no secure mode yet (each node would need its services' "
                                 "keys); use a compose file", param_hint="--secure")
    if swarm and foxglove is not None:
        raise click.BadParameter("a swarm stack cannot publish the live view on the host's loopback only; use "
                                 "a compose file", param_hint="--foxglove")
    if not swarm and panel_port != SWARM_PANEL_PORT:
        raise click.BadParameter("only a swarm stack publishes the orchestrator's port", param_hint="--panel-port")
    if secure is not None:
        from bus.security import TlsIdentity, identities

        for name in identities(sc.n_agents):
            try:
                TlsIdentity(secure, name).check()
            except ValueError as exc:
                raise click.BadParameter(str(exc), param_hint="--secure") from None
    text, n_containers = compose_file_text(scenario, sc.n_agents, out, clock=clock, robot=robot, image=image_tag,
                                           namespace=namespace, output=output, secure=secure, foxglove=foxglove,
                                           extra_run_args=[*(["--no-figures"] if no_figures else []),
                                                           *(["--no-export"] if no_export else [])],
                                           swarm=swarm, panel_port=panel_port)
    if swarm:
        out.mkdir(parents=True, exist_ok=True)  # a stack's bind mount must exist on the orchestrator's node
    if output is None:
        click.echo(text, nl=False)
    else:
        output.write_text(text)
        click.echo(f"wrote {output}: {n_containers} {'services' if swarm else 'containers (and the panel)'}")


@main.command()
@SCENARIO
@click.option("--clock", type=click.Choice(["sim", "real"]), default="sim", show_default=True,
              help="sim: the reference simulator (point robots; a lockstep run of them equals it), or with "
                   "--runtime lockstep runs of the runtime; real: real-time runs of the runtime, as `formation run`.")
@click.option("--runtime", is_flag=True,
              help="With --clock sim: lockstep runs of the runtime (the scenario's robot model, e.g. unicycles) "
                   "instead of the reference simulator; much slower (processes, Zenoh).")
@click.option("--robot", type=click.Choice(["unicycle", "point"]), default=None,
              help="Robot model of the runtime runs (default: the scenario's [world] robot; the reference "
                   "simulator runs point robots).")
@click.option("--runs", type=click.IntRange(min=1), default=3, show_default=True,
              help="Fault-free runs, with seeds from the scenario's seed up.")
@click.option("--margin", type=click.FloatRange(min=1.0), default=1.5, show_default=True,
              help="Thresholds are this many times the largest filtered residual seen after arming.")
@click.option("--arm-after", type=click.FloatRange(min=0.0), default=None,
              help="Arm the detector this long after the start [s] (default: the scenario's [fdi] arm_after).")
@click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/calibrate"),
              show_default=True, help="Where the runtime runs go (not used by the reference simulator).")
@click.option("-o", "output", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the suggested [fdi] table to this file.")
def calibrate(scenario: str, clock: Clock, runtime: bool, robot: RobotModel | None, runs: int, margin: float,
              arm_after: float | None, out: Path, output: Path | None) -> None:
    """Fault-free runs of SCENARIO with fault detection reporting, and an [fdi] table whose thresholds stand
    MARGIN times above the largest filtered residual they showed after arming: how to set the thresholds
    for a team (and, with --clock real, for its real timing)."""
    import dataclasses
    import time

    from formation.runtime.orchestrator import RunError
    from formation.studies.calibrate import calibrate as run_calibration
    from formation.studies.calibrate import method, suggest_table, table_text

    if clock == "sim" and not runtime and robot not in (None, "point"):
        raise click.UsageError(f"the reference simulator runs point robots; give --runtime for lockstep runs of "
                               f"{robot} robots (or --clock real)")
    sc = _load(scenario, robot, fdi="report")
    p = sc.fdi
    assert p is not None  # fdi="report": _load turned fault detection on
    if arm_after is not None:
        p = dataclasses.replace(p, arm_after=arm_after)
        sc = dataclasses.replace(sc, fdi=p)
    how = method(sc, clock=clock, robot=robot, runtime=runtime)
    click.echo(f"calibrating {sc.name}: {runs} fault-free run(s), {how}", err=True)
    last = [time.monotonic()]

    def progress(k: int, n: int) -> None:  # one line per run: a runtime run takes a while
        now = time.monotonic()
        click.echo(f"  fault-free run {k} of {n} (seed {sc.seed + k - 1}) done in {now - last[0]:.1f} s", err=True)
        last[0] = now

    try:
        cal = run_calibration(sc, clock=clock, robot=robot, runs=runs, out=out, progress=progress,
                              runtime=runtime)
    except RunError as exc:
        raise click.ClickException(f"a calibration run failed: {exc}") from exc
    click.echo(f"calibration of {sc.name}: {runs} fault-free run(s), {cal.how}; [fdi] armed after "
               f"{p.arm_after:g} s, filter {p.filter:g} s")
    for seed, _z, _steps, iso in cal.runs:
        if iso:
            click.echo(f"  seed {seed}: with the thresholds in force it isolated "
                       + ", ".join(f"robot {t} (by robot {o} at {k * sc.dt:.2f} s)" for o, t, k in iso[:4]))
    click.echo("largest filtered residual after arming [m/s]:")
    click.echo("  armed after   own block   other blocks")
    for arm in sorted({max(p.arm_after + d, 0.0) for d in (-10.0, -5.0, 0.0, 5.0, 10.0)}):
        if arm < sc.duration:
            own, other = cal.floors(arm)
            mark = "  <- arm_after" if arm == p.arm_after else ""
            click.echo(f"  {arm:9.1f} s   {own:9.4f}   {other:12.4f}{mark}")
    own, other = cal.floors(p.arm_after)
    table = suggest_table(p, own, other, margin)
    text = table_text(table)
    click.echo(f"\nsuggested table (thresholds {margin:g} x the residuals above):\n")
    click.echo(text, nl=False)
    if output is not None:
        output.write_text(text)
        click.echo(f"\nwrote {output}")


@main.command("sweep")
@click.argument("scenario", required=False, default=None)
@click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="The sweep's directory (required unless --report); a rerun with the same arguments resumes it.")
@click.option("--seeds", default=None, metavar="A-B|A,B,...",
              help="Seeds of every combination (default: the scenario's seed).")
@click.option("--set", "sets", multiple=True, metavar="KEY=V1,V2,...",
              help="A scenario key by its dotted path (gains.ko, noise.position_std, faults[0].p) and its values "
                   "(TOML: numbers, strings, [arrays]); repeatable: the cases are the cartesian product.")
@click.option("--clock", type=click.Choice(["sim", "lockstep"]), default="sim", show_default=True,
              help="sim: the reference simulator; lockstep: a lockstep run of the runtime's processes "
                   "(point robots: slower, the real thing).")
@click.option("--jobs", type=click.IntRange(min=1), default=os.cpu_count() or 1, show_default="the cores",
              help="Cases at once on the local process pool.")
@click.option("--scheduler", default=None, metavar="tcp://HOST:8786",
              help="Run the cases on this Dask distributed cluster instead (pip install -e '.[sweep]').")
@click.option("--report", "report_dir", type=click.Path(exists=True, file_okay=False, path_type=Path),
              default=None, help="Print a sweep directory's table (median, p10, p90 per value) and exit.")
@RESILIENCE_OPTION
@click.option("--no-figures", is_flag=True, help="Skip sweep.png.")
def sweep_cmd(scenario: str | None, out: Path | None, seeds: str | None, sets: tuple[str, ...], clock: str,
              jobs: int, scheduler: str | None, report_dir: Path | None, resilience: str | None,
              no_figures: bool) -> None:
    """Run SCENARIO over seeds and parameter values (the cartesian product of every --set, times --seeds),
    on a local process pool or a Dask cluster; write DIR/sweep.csv, sweep.json and sweep.png.

    An interrupted sweep keeps what finished; the same command resumes it.
    """
    from formation.progress import Progress
    from formation.studies.sweep import SweepError, parse_seeds, parse_set, report, sweep

    try:
        if report_dir is not None:
            click.echo(report(report_dir))
            return
        if out is None:
            raise click.UsageError("give --out DIR (or --report DIR)")
        spec = scenario or "paper"
        sc = _load(spec, resilience=resilience)
        specs = [parse_set(text) for text in sets]
        seed_list = parse_seeds(seeds, sc.seed)
        bar = Progress(f"sweep {sc.name}", None)

        def progress(done: int, total: int) -> None:
            bar.set_total(total)
            bar.update(done - bar.done)

        try:
            result = sweep(spec, out, specs, seed_list, clock=clock, jobs=jobs, scheduler=scheduler,
                           figures=not no_figures, progress=progress, resilience=resilience)
        except KeyboardInterrupt:
            bar.close()
            click.echo(f"interrupted: the finished cases are in {out}/cases and {out}/sweep.csv; the same command "
                       "resumes the sweep", err=True)
            sys.exit(130)
        bar.close()
    except SweepError as exc:
        raise click.ClickException(str(exc)) from None
    failed = result.failed
    click.echo(f"{len(result.cases)} cases ({result.resumed} from an earlier run, {result.ran} run now on "
               f"{result.engine}){f', {len(failed)} failed' if failed else ''}: wrote {out}/sweep.csv"
               + ("" if no_figures else f" and {out}/sweep.png"))
    for row in failed[:5]:
        case = ", ".join(f"{k}={row[k]}" for k in [*(s.key for s in specs), "seed"])
        click.echo(f"  failed: {case}: {row['error']}", err=True)


def _host_port(text: str | None) -> tuple[str, int] | None:
    """``"8765"`` or ``"0.0.0.0:8765"`` -> (host, port); loopback unless a host is given."""
    if text is None:
        return None
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise click.BadParameter(f"{text!r} is not [HOST:]PORT", param_hint="--foxglove") from None
    if not 0 <= number <= 65535:
        raise click.BadParameter(f"port {number} is not in 0..65535", param_hint="--foxglove")
    return (host or "127.0.0.1", number)


def _register_processes() -> None:
    from agents.node import cli as agent_cli
    from formation.panel.commands import cli as panel_cli
    from world.node import cli as world_cli

    main.add_command(agent_cli, "agent")
    main.add_command(world_cli, "world")
    main.add_command(panel_cli, "panel")


_register_processes()
