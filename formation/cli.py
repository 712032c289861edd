"""The ``formation`` command line: ``check``, ``sim``, ``plot`` (and the runtime's commands)."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import click

from bus.net import NetOptions, zenoh_options
from experiment.scenario import Scenario, ScenarioError, TopologyWarning, load
from topology.graph import ko_bound, satisfies_bound

SCENARIO = click.argument("scenario", required=False, default="paper")


def _load(spec: str) -> Scenario:
    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
        click.secho(f"warning: {message}", fg="yellow", err=True)

    with warnings.catch_warnings():
        warnings.simplefilter("always", TopologyWarning)
        old = warnings.showwarning
        warnings.showwarning = show
        try:
            return load(spec)
        except ScenarioError as exc:
            raise click.ClickException(str(exc)) from exc
        finally:
            warnings.showwarning = old


def write_json(path: Path, doc: dict) -> None:
    path.write_text(json.dumps(doc, indent=2) + "\n")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """zenoh-formation: decentralized observer-controller for multi-robot centroid and formation tracking.

    SCENARIO is a built-in name (``paper``, the default) or a TOML file.
    """


@main.command()
@SCENARIO
def check(scenario: str) -> None:
    """Graph properties of every topology in the schedule, lambda_m, the bound (33)."""
    sc = _load(scenario)
    g = sc.gains
    click.echo(f"scenario {sc.name}: N = {sc.n_agents}, n = {sc.dim}, "
               f"ko = {g.ko:g}, k1c = {g.k1c:g}, k2c = {g.k2c:g}")
    for at, graph in sc.schedule.graphs():
        lam = graph.lambda_m()
        bound = ko_bound(lam, sc.n_agents, g.k1c, g.k2c)
        kind = "directed" if graph.directed else "undirected"
        click.echo(f"\ntopology at t = {at:g} s ({kind}, {len(graph.edges)} edges)")
        if graph.directed:
            click.echo(f"  strongly connected: {graph.is_strongly_connected()}")
            click.echo(f"  balanced:           {graph.is_balanced()}")
        else:
            click.echo(f"  connected:          {graph.is_connected()}")
        bad = graph.violations()
        click.echo("  paper's condition:  " + ("holds" if not bad else
                                              f"BROKEN ({', '.join(bad)}; Remark 6.1)"))
        click.echo(f"  lambda_m:           {lam:.6g}")
        click.echo(f"  bound (33):         ko > {bound:.6g}  -> ko = {g.ko:g} "
                   + ("meets it" if satisfies_bound(g.ko, lam, sc.n_agents, g.k1c, g.k2c)
                      else "does not meet it (the bound is sufficient, not necessary)"))
        click.echo(f"  slowest decay rate of the estimation error: {graph.slowest_decay_rate(g.ko):.6g} 1/s")
    if sc.schedule.faults:
        click.echo(f"\n{len(sc.schedule.faults)} link fault(s); link state changes at t = "
                   + ", ".join(f"{t:g}" for t in sc.schedule.change_times) + " s")


@main.command()
@SCENARIO
@click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output directory (created).")
@click.option("--centralized", is_flag=True, help="Run the centralized baseline (7)-(8) instead.")
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
def sim(scenario: str, out: Path, centralized: bool, no_figures: bool) -> None:
    """Run the reference simulator; write summary.json, trace.npz and the figures."""
    from tqdm import tqdm

    from formation import figures
    from formation.sim import run

    sc = _load(scenario)
    out.mkdir(parents=True, exist_ok=True)
    with tqdm(total=sc.n_steps, desc=f"sim {sc.name}", unit="step", file=sys.stderr,
              disable=None) as bar:
        trace, summ = run(sc, centralized=centralized, progress=bar.update)
    trace.save(out / "trace.npz")
    write_json(out / "summary.json", summ)
    if not no_figures:
        figures.draw_all(trace, out, sc.tolerance)
    _print_summary(summ, out)


def _print_summary(summ: dict, out: Path) -> None:
    f, s = summ["final"], summ["settling_time"]

    def fmt(v: float | None) -> str:
        return "never" if v is None else f"{v:.2f} s"

    def err(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3g} m"

    click.echo(f"final errors: estimation {err(f['estimation_error'])}, "
               f"centroid {err(f['centroid_error'])}, formation {err(f['formation_error'])}")
    click.echo(f"settled below {summ['tolerance']:g} m: estimation {fmt(s['estimation'])}, "
               f"centroid {fmt(s['centroid'])}, formation {fmt(s['formation'])}")
    click.echo(f"wrote {out}/summary.json, trace.npz and figures ({summ['wall_time']:.2f} s)")


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
def plot(run_dir: Path) -> None:
    """Redraw the figures of a `formation sim` or `formation run` directory."""
    from formation import figures
    from formation.sim import Trace

    trace_path = run_dir / "trace.npz"
    if not trace_path.is_file():
        raise click.ClickException(f"{run_dir}: no trace.npz (is it a sim or run directory?)")
    tol = None
    if (run_dir / "summary.json").is_file():
        tol = json.loads((run_dir / "summary.json").read_text()).get("tolerance")
    for p in figures.draw_all(Trace.load(trace_path), run_dir, tol):
        click.echo(p)




@main.command("run")
@SCENARIO
@click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/latest"),
              show_default=True, help="Output directory (created).")
@click.option("--clock", type=click.Choice(["sim", "real"]), default="real", show_default=True,
              help="sim: lockstep, deterministic; real: wall-clock fixed-rate loops.")
@click.option("--robot", type=click.Choice(["unicycle", "point"]), default=None,
              help="Robot model (default: the scenario's [world] robot).")
@click.option("--step-timeout", type=float, default=2.0, show_default=True,
              help="Lockstep: longest wait for a neighbour's estimate or a command [s].")
@click.option("--max-age", type=float, default=None, help="Real time: staleness limit of estimates [s].")
@click.option("--startup-timeout", type=float, default=30.0, show_default=True)
@click.option("--links", type=click.Choice(["mesh", "neighbours"]), default="mesh", show_default=True,
              help="mesh: gossip links every pair of processes (any peer joining at the orchestrator's "
                   "endpoint reaches every robot); neighbours: each robot links only to the orchestrator, "
                   "the world and its neighbours, gossip off (scales further: use it for large teams).")
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
@zenoh_options
def run_cmd(scenario: str, out: Path, clock: str, robot: str | None, step_timeout: float,
            max_age: float | None, startup_timeout: float, links: str, no_figures: bool,
            **net_kwargs: object) -> None:
    """Run SCENARIO as a distributed system: a world process and one process per robot over Zenoh."""
    from tqdm import tqdm

    from formation.orchestrator import RunError, RunOptions, run

    _load(scenario)  # report scenario errors and topology warnings before spawning anything
    opts = RunOptions(clock=clock, robot=robot, step_timeout=step_timeout, startup_timeout=startup_timeout,
                      max_age=max_age, figures=not no_figures, links=links)
    bar = tqdm(desc=f"run ({clock} clock)", unit="step", file=sys.stderr, disable=None)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done)

    try:
        summ = run(scenario, out, opts, NetOptions.from_click(net_kwargs), progress)
    except RunError as exc:
        bar.close()
        raise click.ClickException(str(exc)) from exc
    except KeyboardInterrupt:
        bar.close()
        click.echo("interrupted: every process stopped, recording closed", err=True)
        sys.exit(130)
    bar.close()
    _print_summary(summ, out)


def _register_runtime() -> None:
    from agents.node import cli as agent_cli
    from world.node import cli as world_cli

    main.add_command(agent_cli, "agent")
    main.add_command(world_cli, "world")


_register_runtime()
