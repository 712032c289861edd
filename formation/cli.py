"""The ``formation`` command line: ``check``, ``sim``, ``plot``, ``run``, and the processes ``agent`` and ``world``.

Floor 5 (the application). Every expected failure ends with one line naming
its cause (a click error, exit code 1 or 2); a traceback means a bug.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from bus.net import NetOptions, zenoh_options
from bus.node import clean_warnings
from experiment.scenario import Scenario, ScenarioError, describe_window, load
from topology.graph import ko_bound, satisfies_bound

SCENARIO = click.argument("scenario", required=False, default="paper")


class _Main(click.Group):
    """The ``formation`` group: every command's warnings are printed by :func:`clean_warnings`."""

    def invoke(self, ctx: click.Context) -> Any:
        with clean_warnings():
            return super().invoke(ctx)


def _load(spec: str, robot: str | None = None) -> Scenario:
    try:
        return load(spec, robot=robot)
    except ScenarioError as exc:
        raise click.ClickException(str(exc)) from exc


def _prepare(out: Path, sc: Scenario) -> None:
    from formation.results import OutDirError, prepare_out_dir, write_scenario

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
def check(scenario: str) -> None:
    """The graph in force in every window of the schedule (switches and link faults): the paper's
    conditions (Remark 6.1), lambda_m, the bound (33)."""
    sc = _load(scenario)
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
    n_faults, n_switches, n_crashes = len(sc.schedule.faults), len(sc.schedule.switches), len(sc.schedule.crashes)
    if n_faults or n_switches or n_crashes:
        click.echo(f"\n{n_switches} topology switch(es), {n_faults} link fault(s), {n_crashes} crash(es): "
                   f"{len(windows)} window(s)")


@main.command()
@SCENARIO
@click.option("--out", "out", type=click.Path(path_type=Path), default=Path("runs/sim"), show_default=True,
              help="Output directory: created, or cleared if it holds an earlier sim or run.")
@click.option("--centralized", is_flag=True, help="Run the centralized baseline (7)-(8) instead.")
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
def sim(scenario: str, out: Path, centralized: bool, no_figures: bool) -> None:
    """Run the reference simulator; write summary.json, trace.npz and the figures."""
    from formation.progress import Progress
    from formation.results import draw_figures, write_json
    from formation.sim import run

    sc = _load(scenario)
    _prepare(out, sc)
    try:
        with Progress(f"sim {sc.name}", sc.n_steps) as bar:
            trace, summ = run(sc, centralized=centralized, progress=bar.update)
    except KeyboardInterrupt:
        click.echo(f"interrupted after {bar.done} of {sc.n_steps} steps: nothing written", err=True)
        sys.exit(130)
    trace.save(out / "trace.npz")
    write_json(out / "summary.json", summ)
    if not no_figures:
        draw_figures(trace, out, sc, sc.tolerance)
    _print_summary(summ, out, figures=not no_figures)


def _print_summary(summ: dict, out: Path, figures: bool, foxglove: bool = False) -> None:
    f, s = summ["final"], summ["settling_time"]

    def fmt(v: float | None) -> str:
        return "never" if v is None else f"{v:g} s"

    def err(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3g} m"

    click.echo(f"final errors: estimation {err(f['estimation_error'])}, "
               f"centroid {err(f['centroid_error'])}, formation {err(f['formation_error'])}")
    click.echo(f"settled below {summ['tolerance']:g} m: estimation {fmt(s['estimation'])}, "
               f"centroid {fmt(s['centroid'])}, formation {fmt(s['formation'])}")
    what = ["summary.json", "trace.npz", *(["figures"] if figures else []),
            *(["foxglove.mcap (open it in Foxglove)"] if foxglove else [])]
    click.echo(f"wrote {', '.join(what[:-1])} and {what[-1]} to {out} ({summ['wall_time']:.2f} s)")


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
def plot(run_dir: Path) -> None:
    """Redraw the figures of a `formation sim` or `formation run` directory.

    A run that never wrote its results (interrupted, crashed, orchestrator
    killed) gets them rebuilt from whatever its recording.mcap holds.
    """
    from formation.results import OutDirError, draw_figures, load_dir_scenario, partial_note, read_json, rebuild
    from formation.sim import Trace

    trace_path = run_dir / "trace.npz"
    try:
        if not trace_path.is_file():
            summ, info = rebuild(run_dir)
            n_steps = info.get("n_steps", "?")
            how = (f"reached step {info['last_step']} of {n_steps}" if "partial" in summ
                   else f"complete, {n_steps} steps")
            cut = "; the recording was cut short" if info["recording"].get("truncated") else ""
            click.echo(f"rebuilt trace.npz, summary.json and figures from {run_dir / 'recording.mcap'} "
                       f"(the run {how}{cut})")
            return
        info = read_json(run_dir / "run.json") if (run_dir / "run.json").is_file() else None
        sc = load_dir_scenario(run_dir, info) if (run_dir / "scenario.toml").is_file() else None
        summ = read_json(run_dir / "summary.json") if (run_dir / "summary.json").is_file() else {}
        tol = sc.tolerance if sc is not None else summ.get("tolerance")
        for p in draw_figures(Trace.load(trace_path), run_dir, sc, tol, partial_note(summ, info)):
            click.echo(p)
    except (OutDirError, ScenarioError) as exc:
        raise click.ClickException(str(exc)) from exc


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
    from formation.foxglove import check
    from formation.foxglove import export as export_run
    from formation.results import OutDirError

    try:
        path = export_run(run_dir, out)
        counts = check(path)
    except (OutDirError, ScenarioError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {path}: {sum(counts.values())} messages on {len(counts)} channels, every one decoded "
               "with its schema")
    if png is not None:
        from formation.foxglove import draw_scene, fault_instants
        from formation.results import load_dir_scenario, read_json

        try:
            info = read_json(run_dir / "run.json") if (run_dir / "run.json").is_file() else None
            around = fault_instants(load_dir_scenario(run_dir, info))  # a run with faults: before, during, after
        except (OutDirError, ScenarioError) as exc:
            raise click.ClickException(str(exc)) from exc
        times, captions = around if around is not None else (None, None)
        click.echo(f"wrote {draw_scene(path, png, title=run_dir.resolve().name, times_s=times, captions=captions)}")


@main.command("run")
@SCENARIO
@click.option("--out", "out", type=click.Path(path_type=Path), default=Path("runs/latest"),
              show_default=True, help="Output directory: created, or cleared if it holds an earlier sim or run.")
@click.option("--clock", type=click.Choice(["sim", "real"]), default="real", show_default=True,
              help="sim: lockstep, deterministic; real: wall-clock fixed-rate loops.")
@click.option("--robot", type=click.Choice(["unicycle", "point"]), default=None,
              help="Robot model (default: the scenario's [world] robot).")
@click.option("--step-timeout", type=click.FloatRange(min=0.0, min_open=True), default=2.0, show_default=True,
              help="Lockstep: longest wait for a neighbour's estimate or a command [s].")
@click.option("--max-age", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Real time: staleness limit of estimates [s] (default 3 dt).")
@click.option("--startup-timeout", type=click.FloatRange(min=0.0, min_open=True), default=30.0,
              show_default=True,
              help="Longest wait for every process to come alive and get ready [s]; the error names the "
                   "ones missing.")
@click.option("--links", type=click.Choice(["mesh", "neighbours"]), default="mesh", show_default=True,
              help="mesh: gossip links every pair of processes (any peer joining at the orchestrator's "
                   "endpoint reaches every robot); neighbours: each robot links only to the orchestrator, "
                   "the world and its neighbours, gossip off (scales further: use it for large teams).")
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
              flag_value="127.0.0.1:8765",
              help="Serve a live Foxglove WebSocket view of the run (default 127.0.0.1:8765 when given alone).")
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
@click.option("--no-export", is_flag=True,
              help="Skip DIR/foxglove.mcap (the run as Foxglove decodes it; `formation export DIR` writes it later).")
@zenoh_options
def run_cmd(scenario: str, out: Path, clock: str, robot: str | None, step_timeout: float,
            max_age: float | None, startup_timeout: float, links: str, restart: str, max_restarts: int,
            spawn: str, log_file: str | None, foxglove: str | None, no_figures: bool, no_export: bool,
            **net_kwargs: object) -> None:
    """Run SCENARIO as a distributed system: a world process and one process per robot over Zenoh."""
    from bus.node import tee_stderr

    tee_stderr(log_file)
    from formation.orchestrator import RunError, RunOptions, describe_partial, run
    from formation.progress import Progress
    from formation.results import OutDirError

    _load(scenario, robot)  # report scenario errors and topology warnings before spawning anything
    opts = RunOptions(clock=clock, robot=robot, step_timeout=step_timeout, startup_timeout=startup_timeout,
                      max_age=max_age, figures=not no_figures, links=links, restart=restart,
                      max_restarts=max_restarts, spawn=spawn, foxglove=_host_port(foxglove), export=not no_export)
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
        orch = getattr(exc, "orchestrator", None)
        what = f"; {describe_partial(orch)}" if orch is not None and orch.outcome is not None else ""
        click.echo(f"interrupted: every process stopped, recording closed{what}", err=True)
        sys.exit(130 if isinstance(exc, KeyboardInterrupt) else exc.code)
    bar.close()
    _print_summary(orch.outcome.summary, out, figures=not no_figures,
                   foxglove=(out / "foxglove.mcap").is_file() and not no_export)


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
    from formation.certs import CertError, mint, unignored_in_git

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
    from formation.containers import ContainerError, build_image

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
def compose(scenario: str, out: Path, clock: str, robot: str | None, namespace: str, image_tag: str,
            output: Path | None, secure: Path | None, foxglove: int | None) -> None:
    """A compose file that runs SCENARIO as separate containers: the orchestrator (--spawn none), the world,
    one robot per container, and the panel under the `panel` profile.

    `docker-compose up` (or `docker compose up`) then writes summary.json,
    trace.npz, recording.mcap, figures and every container's log to OUT on the
    host; every container leaves by itself once the orchestrator has written the
    results. (Not --abort-on-container-exit: a robot container killed on purpose
    would end the whole run.)
    """
    from formation.containers import compose_file_text

    sc = _load(scenario, robot)
    if secure is not None:
        from bus.security import TlsIdentity, identities

        for name in identities(sc.n_agents):
            try:
                TlsIdentity(secure, name).check()
            except ValueError as exc:
                raise click.BadParameter(str(exc), param_hint="--secure") from None
    text, n_containers = compose_file_text(scenario, sc.n_agents, out, clock=clock, robot=robot, image=image_tag,
                                           namespace=namespace, output=output, secure=secure, foxglove=foxglove)
    if output is None:
        click.echo(text, nl=False)
    else:
        output.write_text(text)
        click.echo(f"wrote {output}: {n_containers} containers (and the panel)")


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
    from formation.panel import cli as panel_cli
    from world.node import cli as world_cli

    main.add_command(agent_cli, "agent")
    main.add_command(world_cli, "world")
    main.add_command(panel_cli, "panel")


_register_processes()
