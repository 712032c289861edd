"""``formation panel``: inject faults into a running team, from a script or a live terminal panel.

Floor 5 (the application). The panel is a Zenoh peer of its own that talks
only to the orchestrator, the single owner of a run's faults: each request
goes to the orchestrator's ``<ns>/panel`` queryable, which acknowledges it
(with the step it takes effect at) or refuses it with a reason
(:mod:`formation.faults.desk`). The panel never talks to the robots.

Finding the run: ``--run DIR`` reads the namespace and the orchestrator's
endpoint from ``DIR/run.json`` (default: the run under ``runs/`` started last
that is still running, :func:`formation.panel.client.find_run`);
``--connect ENDPOINT`` and ``--namespace NS`` name them directly. The panel's
options may come before or after the command.

- one-shot commands (exit 0 when acknowledged, 1 with one line when refused):
  ``drop A B``, ``restore A B``, ``loss A B P``, ``delay A B STEPS``,
  ``burst A B G2B B2G``, ``jitter A B MS``, ``partition 1,2 3,4,5``,
  ``isolate I``, ``heal``, ``kill I``, ``restart I [--cold]``, ``stuck I``,
  ``bias I BX BY ...``, ``sensor I BX BY ...``, ``drift I RX RY ...``,
  ``noise I STD``, ``lie I OX OY ... [--blocks 1,2]``, ``release I``,
  ``status``, ``wait-step K``; every one that applies a fault takes
  ``--for S`` (it ends by itself S seconds of run time later);
- ``--script FILE.toml``: ``[[faults]]``, ``[[crashes]]``,
  ``[[actuator_faults]]`` and ``[[robot_faults]]`` in the scenario's own
  schema, times counted from the run's start, each submitted as a scheduled
  fault;
- ``chaos``: a seeded random fault schedule, one fault at a time, each healed
  before the next, everything healed at the end (Jepsen's nemesis);
- no command: the live terminal panel (:mod:`formation.panel.tui`).
"""

from __future__ import annotations

import contextlib
import json
import random
import sys
import tomllib
from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import replace
from pathlib import Path
from typing import Any

import click

from bus import security, wire
from bus.net import NetOptions, zenoh_options
from experiment.scenario import ScenarioError, check_fault_tables
from formation.faults.desk import Refused, entry_times
from formation.panel.client import (
    LIE_MODES,
    REQUEST_TIMEOUT_S,
    PanelClient,
    PanelError,
    connect,
    fault_lines,
    isolated_text,
    lie_args,
    parse_groups,
    rejections,
    shows_isolated,
)

__all__ = ["CHAOS_KINDS", "chaos_schedule", "cli", "format_status"]

# --------------------------------------------------------------------------- chaos


def chaos_schedule(*, seed: int, start: float, interval: float, duration: float, kinds: list[str],
                   links: list[tuple[int, int]], n_agents: int, dt: float, dim: int = 2,
                   down: Mapping[int, Sequence[tuple[float, float]]] | None = None) -> list[tuple[str, dict[str, Any]]]:
    """A seeded fault schedule: ``(table, entry)`` in the scenario's schema, one fault per ``interval``.

    Each fault lasts 70 % of its interval (healed before the next starts);
    the last one ends by ``start + duration``. Times are run times [s],
    rounded to the step ``dt``. The magnitudes drawn (:data:`CHAOS_KINDS`):
    loss p 0.2-0.6, delay 1-5 steps, burst p_good_to_bad 0.05-0.2 and
    p_bad_to_good 0.2-0.5 (loss 0 / 1), jitter up to 10-50 ms, a bias or a
    sensor offset of 0.02-0.06 m/s or 0.05-0.2 m, a drift of 0.005-0.02 m/s,
    a noise burst of 0.02-0.1 m, a lie of 0.1-0.3 m on the liar's own block
    (each vector in a random direction of the ``dim`` coordinates).

    ``down``: per robot, the ``(at, restart)`` of crashes already scheduled. A kill drawn for a robot that is down
    then goes to the next robot up (cyclically), or is left out when none is; the draws are the same either way,
    so a seed's other faults do not change.
    """
    rng = random.Random(seed)
    down = down or {}

    def up_throughout(i: int, t0: float, t1: float) -> bool:
        return all(t1 <= at or restart <= t0 for at, restart in down.get(i, ()))
    out: list[tuple[str, dict[str, Any]]] = []

    def on_grid(t: float) -> float:
        return float(f"{round(t / dt) * dt:.12g}")

    k = 0
    while start + (k + 1) * interval <= start + duration + 1e-9:
        t0, t1 = on_grid(start + k * interval), on_grid(start + (k + 0.7) * interval)
        kind = rng.choice(kinds)
        if kind == "drop":
            a, b = rng.choice(links)
            out.append(("faults", {"link": [a, b], "kind": "drop", "start": t0, "end": t1}))
        elif kind == "loss":
            a, b = rng.choice(links)
            out.append(("faults", {"link": [a, b], "kind": "loss", "p": round(rng.uniform(0.2, 0.6), 2),
                                   "start": t0, "end": t1}))
        elif kind == "delay":
            a, b = rng.choice(links)
            out.append(("faults", {"link": [a, b], "kind": "delay", "steps": rng.randint(1, 5),
                                   "start": t0, "end": t1}))
        elif kind == "partition":
            robots = list(range(1, n_agents + 1))
            rng.shuffle(robots)
            cut = rng.randint(1, n_agents - 1)
            group = set(robots[:cut])
            for a, b in links:
                if (a in group) != (b in group):
                    out.append(("faults", {"link": [a, b], "kind": "drop", "start": t0, "end": t1}))
        elif kind == "kill":
            i = rng.randint(1, n_agents)
            free = [j for j in (*range(i, n_agents + 1), *range(1, i)) if up_throughout(j, t0, t1)]
            if free:
                out.append(("crashes", {"agent": free[0], "at": t0, "restart": t1, "warm": True}))
        elif kind == "burst":
            a, b = rng.choice(links)
            out.append(("faults", {"link": [a, b], "kind": "burst", "p_good_to_bad": round(rng.uniform(0.05, 0.2), 3),
                                   "p_bad_to_good": round(rng.uniform(0.2, 0.5), 3), "start": t0, "end": t1}))
        elif kind == "jitter":
            a, b = rng.choice(links)
            out.append(("faults", {"link": [a, b], "kind": "jitter", "max_ms": float(rng.randint(10, 50)),
                                   "start": t0, "end": t1}))
        elif kind in ("stuck", "bias"):
            entry: dict[str, Any] = {"agent": rng.randint(1, n_agents), "kind": kind, "start": t0, "end": t1}
            if kind == "bias":
                entry["bias"] = _direction(rng, dim, rng.uniform(0.02, 0.06))
            out.append(("actuator_faults", entry))
        elif kind in _CHAOS_ROBOT_FAULTS:
            table_kind, key, low, high = _CHAOS_ROBOT_FAULTS[kind]
            i = rng.randint(1, n_agents)
            size = rng.uniform(low, high)
            value: Any = round(size, 4) if key == "std" else _direction(rng, dim, size)
            out.append(("robot_faults", {"agent": i, "kind": table_kind, key: value, "start": t0, "end": t1}))
        else:
            raise PanelError(f"unknown chaos kind {kind!r} ({', '.join(CHAOS_KINDS)})")
        k += 1
    return out


def _direction(rng: random.Random, dim: int, size: float) -> list[float]:
    """A vector of length ``size`` in a random direction (rounded to 0.1 mm)."""
    v = [rng.gauss(0.0, 1.0) for _ in range(dim)]
    norm = sum(c * c for c in v) ** 0.5 or 1.0
    return [round(size * c / norm, 4) for c in v]


#: Chaos's sensor faults and lies: (the robot_faults kind, its key, the magnitude's range).
_CHAOS_ROBOT_FAULTS = {"sensor": ("sensor_bias", "bias", 0.05, 0.2), "drift": ("sensor_drift", "rate", 0.005, 0.02),
                       "noise": ("noise_burst", "std", 0.02, 0.1), "lie": ("lie", "offset", 0.1, 0.3)}

CHAOS_KINDS = ("drop", "loss", "delay", "partition", "kill", "burst", "jitter", "stuck", "bias", "sensor", "drift",
               "noise", "lie")


# --------------------------------------------------------------------------- command line


def _acknowledge(reply: dict[str, Any], what: str) -> None:
    if not reply["ok"]:
        raise PanelError(f"refused: {reply.get('reason', 'no reason given')}")
    events = (reply.get("data") or {}).get("events", [])
    ends = sorted({e["end"] for e in events if isinstance(e, dict) and isinstance(e.get("end"), int | float)})
    until = f", ends by itself at t = {ends[0]:g} s" if ends else ""
    click.echo(f"{what}: acknowledged, takes effect at step {reply.get('step')}{until} "
               f"({len(events)} fault event{'s' if len(events) != 1 else ''})")


#: What ``--backend docker`` applies to the real network and containers (the rest stays logical).
NETWORK_OPS = frozenset({"drop", "restore", "loss", "lossy", "partition", "isolate", "heal", "kill", "restart",
                         "pause", "unpause"})


def _client(ctx: click.Context) -> AbstractContextManager[PanelClient]:
    """A session joined to the run: ``--connect``; with ``--backend docker`` (and no ``--connect``) the
    project's orchestrator container, at its address on the compose network (its run.json names the
    container's own 0.0.0.0); else ``--run DIR`` or the newest running run under runs/."""
    net, run_dir = ctx.obj["net"], ctx.obj["run"]
    if ctx.obj["backend"] == "docker" and not net.connect:
        from formation.deploy.containers import PORT, ContainerError, DockerBackend

        if run_dir is not None and (run_dir / "run.json").is_file():  # the namespace it ran in
            with contextlib.suppress(OSError, ValueError):
                net = replace(net, namespace=str(json.loads((run_dir / "run.json").read_text())["namespace"]))
        try:
            address = DockerBackend(ctx.obj["project"]).ip("orchestrator")
        except ContainerError as exc:
            raise PanelError(str(exc)) from exc
        net, run_dir = replace(net, connect=(f"{net.scheme}/{address}:{PORT}",)), None
    return connect(net, run_dir, ctx.obj["timeout"], ctx.obj["identity"], say=_say_on_a_terminal)


def _say_on_a_terminal(text: str) -> None:
    """A line of progress (what the panel waits for) on a terminal; a script's stderr keeps only the outcome."""
    if sys.stderr.isatty():
        click.echo(text, err=True)


def _send(ctx: click.Context, op: str, what: str, *, for_s: float | None = None, **args: Any) -> None:
    if for_s is not None:
        args["for"] = for_s
        what = f"{what} --for {for_s:g}"
    if ctx.obj["backend"] == "docker":
        if for_s is not None and op in NETWORK_OPS:
            raise PanelError(f"{what}: --for needs the zenoh backend (on the real network a fault ends with "
                             "restore, heal, restart or unpause)")
        if op in NETWORK_OPS:
            _send_docker(ctx, op, what, args)
            return
        if op == "delay":
            raise PanelError("a delay at the network level needs tc netem, which these machines' kernels lack; "
                             "without --backend docker it is a logical delay the robots apply")
    elif op in ("pause", "unpause", "lossy"):
        raise PanelError(f"{op} acts on a container: it needs --backend docker")
    with _client(ctx) as client:
        _acknowledge(client.request(op, **args), what)


def _send_docker(ctx: click.Context, op: str, what: str, args: dict[str, Any]) -> None:
    """Apply a fault to the compose project's network and containers, then put it on the run's record.

    The record carries the time at which the rules were in place in every
    namespace (the fault's true start or end); the orchestrator turns it into
    the step the run was at then, which is printed.
    """
    from formation.deploy.containers import ContainerError, DockerBackend

    backend = DockerBackend(ctx.obj["project"])
    try:
        present = backend.containers()
        robots = sorted(int(s.split("-", 1)[1]) for s in present if s.startswith("robot-"))
        running = set(backend.services())
        # the peers of a cut: the processes' containers that run (a killed one has no namespace to change)
        processes: list[int | str] = ["orchestrator", "world", *robots]
        everyone = [t for t in processes if backend.service(t) in running]
        event, kind, targets, params = "apply", op, [], {}
        if op in ("drop", "restore", "loss"):
            a, b = args["a"], args["b"]
            for i in (a, b):
                if i not in robots:
                    raise PanelError(f"robot {i} has no container in compose project {backend.project!r}")
            targets = [a, b]
            if op == "restore":
                change = backend.uncut(a, b)
                event, kind = "end", "drop"
            else:
                change = backend.cut(a, b, args.get("p"))
                params = {"p": args["p"]} if op == "loss" else {}
        elif op == "partition":
            groups = [list(g) for g in args["groups"]]
            listed = {i for g in groups for i in g}
            if not listed <= set(robots):
                raise PanelError(f"robots {sorted(listed - set(robots))} have no container")
            rest = [t for t in everyone if t not in listed]
            change = backend.partition([[i for i in g if i in everyone] for g in groups] + [rest])
            targets = groups
        elif op in ("isolate", "lossy"):
            target = args["robot"] if op == "isolate" else args["target"]
            if backend.service(target) not in present:
                raise PanelError(f"{backend.service(target)} has no container in compose project "
                                 f"{backend.project!r}")
            change = backend.isolate(target, everyone, args.get("p"))
            targets = [target]
            if op == "lossy":
                kind, params = "loss", {"p": args["p"]}
        elif op == "heal":
            change = backend.heal(["orchestrator", "world", *robots])
            event, targets = "end", everyone
        else:  # kill, restart, pause, unpause
            target = args.get("robot", args.get("target"))
            if target is None:
                raise PanelError(f"{what}: names no robot or container")
            verb = {"kill": "kill", "restart": "start", "pause": "pause", "unpause": "unpause"}[op]
            change = backend.docker(verb, target)
            event = "end" if op in ("restart", "unpause") else "apply"
            kind = {"kill": "crash", "restart": "restart"}.get(op, "pause")
            targets = [target]
    except ContainerError as exc:
        raise PanelError(str(exc)) from exc
    done = (f"{len(change.namespaces)} namespace{'s' if len(change.namespaces) != 1 else ''} of compose project "
            f"{backend.project!r} in {change.seconds:.2f} s")
    try:
        with _client(ctx) as client:
            reply = client.request("record", event=event, kind=kind, targets=targets, params=params,
                                   wall=change.wall)
        if not reply["ok"]:
            raise PanelError(reply.get("reason", "refused"))
    except (PanelError, ContainerError) as exc:
        click.echo(f"{what}: in place ({done})")
        click.echo(f"warning: applied, but not on the run's record: {exc}", err=True)
        return
    click.echo(f"{what}: in place at step {reply.get('step')} ({done})")


class _PanelGroup(click.Group):
    """Turns :class:`PanelError` into one line and exit code 1; takes its options after the command too.

    ``formation panel drop 1 2 --run DIR`` is ``formation panel --run DIR drop 1 2``: every option of
    the panel itself (``--run``, ``--timeout``, the Zenoh flags, ...) found after the command is moved
    before it (the commands' own options, ``--json``, ``--cold``, ``--seed``, ... do not clash with them).
    """

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        return super().parse_args(ctx, _own_options_first(self, args))

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except PanelError as exc:
            raise click.ClickException(str(exc)) from exc


def _own_options_first(group: click.Group, args: list[str]) -> list[str]:
    """``args`` with the group's own options (and their values) that follow the command moved before it."""
    takes_value: dict[str, bool] = {}
    for param in group.params:
        if isinstance(param, click.Option) and param.name != "help":
            for name in param.opts:
                takes_value[name] = not param.is_flag
            for name in param.secondary_opts:
                takes_value[name] = False
    k = 0
    while k < len(args) and args[k] not in group.commands:  # the command: the first word not an option's value
        if args[k] == "--":
            return args
        k += 2 if takes_value.get(args[k]) else 1
    if k >= len(args):
        return args
    before, command, after, rest = list(args[:k]), args[k], [], args[k + 1:]
    j = 0
    while j < len(rest):
        word = rest[j]
        if word == "--":
            after += rest[j:]
            break
        name = word.split("=", 1)[0]
        if name in takes_value:
            width = 2 if takes_value[name] and "=" not in word else 1
            before += rest[j:j + width]
            j += width
        else:
            after.append(word)
            j += 1
    return [*before, command, *after]


@click.group("panel", cls=_PanelGroup, invoke_without_command=True)
@click.option("--run", "run_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="The run's directory: namespace and endpoint from its run.json (default: the run under runs/ "
                   "started last that is still running).")
@click.option("--script", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Play the [[faults]], [[crashes]], [[actuator_faults]] and [[robot_faults]] of this TOML "
                   "file (the scenario's schema, times from the run's start).")
@click.option("--timeout", type=click.FloatRange(min=0.0, min_open=True), default=REQUEST_TIMEOUT_S,
              show_default=True, help="Longest wait for the run and for each answer [s].")
@click.option("--backend", type=click.Choice(["zenoh", "docker"]), default="zenoh", show_default=True,
              help="zenoh: faults the processes apply (logical, replayable); docker: faults on the real network "
                   "and containers of a compose project (iptables, docker kill/start/pause), put on the record.")
@click.option("--project", default=None, envvar="COMPOSE_PROJECT_NAME",
              help="With --backend docker: the compose project (default $COMPOSE_PROJECT_NAME, else the "
                   "current folder's name, as docker-compose names it).")
@click.option("--identity", type=click.Choice([security.PANEL, security.OBSERVER]), default=security.PANEL,
              show_default=True, help="With --secure: panel may inject faults; observer may only read the status.")
@zenoh_options
@click.pass_context
def cli(ctx: click.Context, run_dir: Path | None, script: Path | None, timeout: float, backend: str,
        project: str | None, identity: str, **net_kwargs: object) -> None:
    """Inject faults into a running `formation run`: one-shot commands, a script, chaos, or (no command) a live panel.

    The panel talks only to the run's orchestrator, which applies each request
    at a coming step (in lockstep beyond every step already permitted, so the
    run stays reproducible) or refuses it with a reason. Its options may come
    before or after the command.
    """
    ctx.ensure_object(dict)
    if backend == "docker" and not project:
        from formation.deploy.containers import ContainerError, default_project

        try:
            project = default_project(Path.cwd())
        except ContainerError as exc:
            raise click.UsageError(str(exc)) from exc
    ctx.obj.update(net=NetOptions.from_click(net_kwargs), run=run_dir, timeout=timeout, backend=backend,
                   project=project, identity=identity)
    if ctx.invoked_subcommand is not None:
        if script is not None:
            raise click.UsageError("--script plays a file; it takes no command")
        return
    if script is not None:
        _play_script(ctx, script)
        return
    from formation.panel.tui import run_tui

    with _client(ctx) as client:
        run_tui(client)


def _play_script(ctx: click.Context, script: Path) -> None:
    try:
        doc = tomllib.loads(script.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise PanelError(f"{script}: cannot read it as TOML: {exc}") from exc
    with _client(ctx) as client:
        status = client.status()
        try:  # here, so that the error names the script's own entries and keys (the desk checks them again)
            if "dim" in status:  # an orchestrator of before 2026-12-16 does not say: only the desk checks then
                check_fault_tables(doc, str(script), len(status["robots"]), status["dim"])
        except ScenarioError as exc:
            raise PanelError(str(exc)) from exc
        entries = [(table, entry) for table in wire.FAULT_TABLES for entry in doc.get(table, [])]
        if not entries:
            raise PanelError(f"{script}: no [[faults]], [[crashes]], [[actuator_faults]] or [[robot_faults]] to play")
        _submit(client, entries, "script", str(script))


def _submit(client: PanelClient, entries: list[tuple[str, dict[str, Any]]], source: str, what: str) -> None:
    """Every entry in one request: all are scheduled, or none (with the reason)."""
    reply = client.request("schedule", entries=[[table, entry] for table, entry in entries], source=source)
    if not reply["ok"]:
        raise PanelError(f"refused: {reply.get('reason')} (nothing of {what} was scheduled)")
    click.echo(f"{what}: {len(entries)} faults scheduled, the first at step {reply.get('step')}")


#: A command that takes numbers: ``-3`` is a value (refused with its reason, or a negative bias), not an option.
NUMBERS = {"ignore_unknown_options": True}
ROBOT_ID = click.IntRange(min=1)


#: ``--for S`` on every command that applies a fault.
FOR_S = click.option("--for", "for_s", type=click.FloatRange(min=0.0, min_open=True), default=None, metavar="S",
                     help="End the fault by itself S seconds of run time after it starts (at least one step); "
                          "the record says when.")


def _link_cmd(name: str, op: str, help_text: str, timed: bool) -> None:
    @click.argument("a", type=ROBOT_ID)
    @click.argument("b", type=ROBOT_ID)
    @click.pass_context
    def command(ctx: click.Context, a: int, b: int, for_s: float | None = None) -> None:
        _send(ctx, op, f"{name} {a} {b}", a=a, b=b, for_s=for_s)

    cli.command(name, help=help_text, context_settings=NUMBERS)(FOR_S(command) if timed else command)


_link_cmd("drop", "drop", "Drop link A-B: nothing crosses, both directions, until restore or heal (or --for).", True)
_link_cmd("restore", "restore", "End every panel fault on link A-B.", False)


@cli.command("loss", help="Lose each message on link A-B with probability P (seeded, as in a scenario).",
             context_settings=NUMBERS)
@click.argument("a", type=ROBOT_ID)
@click.argument("b", type=ROBOT_ID)
@click.argument("p", type=click.FloatRange(0.0, 1.0))
@FOR_S
@click.pass_context
def loss_cmd(ctx: click.Context, a: int, b: int, p: float, for_s: float | None) -> None:
    _send(ctx, "loss", f"loss {a} {b} {p:g}", a=a, b=b, p=p, for_s=for_s)


@cli.command("burst", help="Bursty loss on link A-B: a two-state (Gilbert-Elliott) chain per direction that goes "
                           "bad with probability G2B per step and good again with B2G; a message is lost with "
                           "--loss-bad in the bad state (default 1) and --loss-good in the good one (default 0).",
             short_help="Bursty (Gilbert-Elliott) loss on link A-B.", context_settings=NUMBERS)
@click.argument("a", type=ROBOT_ID)
@click.argument("b", type=ROBOT_ID)
@click.argument("g2b", type=click.FloatRange(0.0, 1.0))
@click.argument("b2g", type=click.FloatRange(0.0, 1.0))
@click.option("--loss-good", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True)
@click.option("--loss-bad", type=click.FloatRange(0.0, 1.0), default=1.0, show_default=True)
@FOR_S
@click.pass_context
def burst_cmd(ctx: click.Context, a: int, b: int, g2b: float, b2g: float, loss_good: float, loss_bad: float,
              for_s: float | None) -> None:
    _send(ctx, "burst", f"burst {a} {b} {g2b:g} {b2g:g}", a=a, b=b, p_good_to_bad=g2b, p_bad_to_good=b2g,
          loss_good=loss_good, loss_bad=loss_bad, for_s=for_s)


@cli.command("jitter", help="Real time: each message on link A-B is taken a seeded uniform 0..MS ms after it "
                            "arrived (a lockstep run refuses it: it delivers every message at its step).",
             short_help="Real time: up to MS ms of extra delay per message on A-B.", context_settings=NUMBERS)
@click.argument("a", type=ROBOT_ID)
@click.argument("b", type=ROBOT_ID)
@click.argument("max_ms", type=click.FloatRange(min=0.0, min_open=True), metavar="MS")
@FOR_S
@click.pass_context
def jitter_cmd(ctx: click.Context, a: int, b: int, max_ms: float, for_s: float | None) -> None:
    _send(ctx, "jitter", f"jitter {a} {b} {max_ms:g}", a=a, b=b, max_ms=max_ms, for_s=for_s)


@cli.command("delay", help="Delay link A-B by STEPS steps: it carries the estimates of STEPS steps before.",
             context_settings=NUMBERS)
@click.argument("a", type=ROBOT_ID)
@click.argument("b", type=ROBOT_ID)
@click.argument("steps", type=click.IntRange(min=1))
@FOR_S
@click.pass_context
def delay_cmd(ctx: click.Context, a: int, b: int, steps: int, for_s: float | None) -> None:
    _send(ctx, "delay", f"delay {a} {b} {steps}", a=a, b=b, steps=steps, for_s=for_s)


@cli.command("partition", help="Drop every link between the groups, for instance `partition 1,2 3,4,5` "
                               "(robots not listed form one more group).",
             short_help="Drop every link between groups of robots: partition 1,2 3,4,5.")
@click.argument("groups", nargs=-1, required=True)
@FOR_S
@click.pass_context
def partition_cmd(ctx: click.Context, groups: tuple[str, ...], for_s: float | None) -> None:
    _send(ctx, "partition", f"partition {' '.join(groups)}", groups=parse_groups(groups), for_s=for_s)


def _robot_cmd(name: str, help_text: str, timed: bool) -> None:
    @click.argument("robot", type=ROBOT_ID, metavar="I")
    @click.pass_context
    def command(ctx: click.Context, robot: int, for_s: float | None = None) -> None:
        _send(ctx, name, f"{name} {robot}", robot=robot, for_s=for_s)

    cli.command(name, help=help_text, context_settings=NUMBERS)(FOR_S(command) if timed else command)


@cli.command("isolate", help="Drop every link of robot I (TARGET); with --backend docker, TARGET may also be "
                             "world or orchestrator: its container is cut from every other.")
@click.argument("target")
@FOR_S
@click.pass_context
def isolate_cmd(ctx: click.Context, target: str, for_s: float | None) -> None:
    chosen = _target(target)
    if isinstance(chosen, str) and ctx.obj["backend"] != "docker":
        raise PanelError(f"isolate {target}: only a robot id can be isolated without --backend docker "
                         "(the world and the orchestrator are isolated in their containers' network)")
    _send(ctx, "isolate", f"isolate {target}", robot=chosen, for_s=for_s)


_robot_cmd("kill", "Crash robot I: it is down from the coming step (its process is SIGKILLed); with --for it "
                   "restarts warm S seconds later.", True)
_robot_cmd("stuck", "Stick robot I's actuators: its applied input is 0 (its observer does not know).", True)
_robot_cmd("release", "End the panel's actuator faults, sensor faults and lies on robot I.", False)


def _vector_cmd(name: str, op: str, key: str, metavar: str, help_text: str, short: str) -> None:
    @click.argument("robot", type=ROBOT_ID, metavar="I")
    @click.argument("vector", type=float, nargs=-1, required=True, metavar=metavar)
    @FOR_S
    @click.pass_context
    def command(ctx: click.Context, robot: int, vector: tuple[float, ...], for_s: float | None) -> None:
        args: dict[str, Any] = {"robot": robot, key: list(vector)}
        what = f"{name} {robot} {' '.join(f'{v:g}' for v in vector)}"
        _send(ctx, op, what, for_s=for_s, **args)

    cli.command(name, help=help_text, short_help=short, context_settings=NUMBERS)(command)


_vector_cmd("sensor", "sensor", "bias", "BX BY ...",
            "Put robot I's measured position off by BX BY ... [m] (a sensor bias: its observer sees it, the "
            "world's truth does not).", "Offset robot I's measured position [m].")
_vector_cmd("drift", "drift", "rate", "RX RY ...",
            "Let robot I's measured position drift by RX RY ... [m/s] times the time since the fault began.",
            "Drift robot I's measured position [m/s].")


@cli.command("lie", help="Robot I publishes a lie on its own block (or on --blocks): --mode offset (the default), "
                         "its estimate plus V = OX OY ... [m]; drift, plus V = RX RY ... [m/s] times the time since "
                         "it began; noise, plus Gaussian noise of V = STD [m] (seeded); frozen, those blocks as "
                         "they were at its first step (no V); accuse, nothing changed (no V). Any mode may add "
                         "--accuse (false accusations by the liar), --forge (accusations made up in other robots' "
                         "names), --excuse (it lies about its own scores too), --false-fdi (FDI exclusions it "
                         "announces) and --forge-fdi (FDI exclusions made up in other robots' names). Its own "
                         "observer and controller are unchanged (docs/resilience.md, Lie kinds).",
             short_help="Robot I publishes a lie [m].", context_settings=NUMBERS)
@click.argument("robot", type=ROBOT_ID, metavar="I")
@click.argument("values", type=float, nargs=-1, metavar="[V ...]")
@click.option("--mode", type=click.Choice(LIE_MODES), default="offset", show_default=True,
              help="What the liar publishes on its blocks.")
@click.option("--blocks", default=None, metavar="1,2,...|all",
              help="The robots whose blocks of the published estimate carry the lie (default: the liar's own).")
@click.option("--accuse", default=None, metavar="2,4", help="False accusations of these robots, at its first step.")
@click.option("--forge", default=None, metavar="A:V,...",
              help="Accusations made up in other robots' names: robot A accuses robot V, at its first step.")
@click.option("--excuse", type=click.FloatRange(min=0.0, min_open=True), default=None, metavar="SCORE",
              help="While in force it also lies about its own scores: it claims SCORE (> 0) for two other senders, "
                   "so that the receivers' relay test excuses it.")
@click.option("--false-fdi", "false_fdi", default=None, metavar="1,2",
              help="With [fdi]: it announces the FDI exclusion of these robots at its first step (with the "
                   "blocklist on, an exclusion takes F + 1 announcers: it alone excludes nobody).")
@click.option("--forge-fdi", "forge_fdi", default=None, metavar="1,2",
              help="With [fdi]: it carries announcements of these robots' FDI exclusion made up in F + 1 other "
                   "robots' names, at its first step (refused by the robots under --secure with [resilience] "
                   "authenticated = true: the announcements are signed).")
@FOR_S
@click.pass_context
def lie_cmd(ctx: click.Context, robot: int, values: tuple[float, ...], mode: str, blocks: str | None,
            accuse: str | None, forge: str | None, excuse: float | None, false_fdi: str | None,
            forge_fdi: str | None, for_s: float | None) -> None:
    try:
        args, what = lie_args(robot, list(values), mode, blocks, accuse, forge, excuse, false_fdi, forge_fdi)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    _send(ctx, "lie", what, for_s=for_s, **args)


@cli.command("noise", help="More Gaussian noise on robot I's measured position: STD [m] per coordinate (seeded).",
             context_settings=NUMBERS)
@click.argument("robot", type=ROBOT_ID, metavar="I")
@click.argument("std", type=click.FloatRange(min=0.0, min_open=True))
@FOR_S
@click.pass_context
def noise_cmd(ctx: click.Context, robot: int, std: float, for_s: float | None) -> None:
    _send(ctx, "noise", f"noise {robot} {std:g}", robot=robot, std=std, for_s=for_s)


def _target(text: str) -> int | str:
    """A container target: a robot id, or a service name (world, orchestrator)."""
    return int(text) if text.isdigit() else text


def _target_cmd(name: str, help_text: str) -> None:
    @cli.command(name, help=help_text)
    @click.argument("target")
    @click.pass_context
    def command(ctx: click.Context, target: str) -> None:
        _send(ctx, name, f"{name} {target}", target=_target(target))


_target_cmd("pause", "--backend docker: pause TARGET's container (a robot id, world or orchestrator).")
_target_cmd("unpause", "--backend docker: unpause TARGET's container.")


@cli.command("lossy", help="--backend docker: lose P of the packets to and from TARGET's container, every peer.",
             context_settings=NUMBERS)
@click.argument("target")
@click.argument("p", type=click.FloatRange(0.0, 1.0))
@click.pass_context
def lossy_cmd(ctx: click.Context, target: str, p: float) -> None:
    _send(ctx, "lossy", f"lossy {target} {p:g}", target=_target(target), p=p)


@cli.command("restart", help="Restart down robot I: warm (a neighbour's estimate) unless --cold.",
             context_settings=NUMBERS)
@click.argument("robot", type=ROBOT_ID, metavar="I")
@click.option("--cold", is_flag=True, help="Start from the scenario's initial estimate instead.")
@click.pass_context
def restart_cmd(ctx: click.Context, robot: int, cold: bool) -> None:
    _send(ctx, "restart", f"restart {robot}{' --cold' if cold else ''}", robot=robot, cold=cold)


@cli.command("bias", help="Add a bias BX BY ... [m/s] to robot I's applied input (one number per dimension).",
             short_help="Add a bias [m/s] to robot I's applied input.", context_settings=NUMBERS)
@click.argument("robot", type=ROBOT_ID, metavar="I")
@click.argument("bias", type=float, nargs=-1, required=True, metavar="BX BY ...")
@FOR_S
@click.pass_context
def bias_cmd(ctx: click.Context, robot: int, bias: tuple[float, ...], for_s: float | None) -> None:
    _send(ctx, "bias", f"bias {robot} {' '.join(f'{b:g}' for b in bias)}", robot=robot, bias=list(bias),
          for_s=for_s)


@cli.command("heal", help="End every panel fault, and restart (warm) every robot a panel killed.")
@click.pass_context
def heal_cmd(ctx: click.Context) -> None:
    _send(ctx, "heal", "heal")


@cli.command("status", help="Per-robot table, link states and the faults in force.")
@click.option("--json", "as_json", is_flag=True, help="The orchestrator's status document as JSON.")
@click.pass_context
def status_cmd(ctx: click.Context, as_json: bool) -> None:
    with _client(ctx) as client:
        doc = client.status()
    if as_json:
        click.echo(json.dumps(doc, indent=2))
        return
    click.echo("\n".join(format_status(doc)))


@cli.command("wait-step", help="Block until the run reaches step K (for scripts).", context_settings=NUMBERS)
@click.argument("step", type=click.IntRange(min=0), metavar="K")
@click.pass_context
def wait_step_cmd(ctx: click.Context, step: int) -> None:
    with _client(ctx) as client:
        n_steps = client.status()["n_steps"]
        if step > n_steps:
            raise PanelError(f"the run ends at step {n_steps}; it never reaches step {step}")
        now = client.wait_step(step, timeout=max(ctx.obj["timeout"], 3600.0))
    click.echo(f"the run is at step {now}")


@cli.command("chaos", help="A seeded random fault schedule from now on: one fault at a time, each healed "
                           "before the next, everything healed at the end.")
@click.option("--seed", type=int, required=True, help="Seed of the schedule (the same seed, the same faults).")
@click.option("--interval", type=click.FloatRange(min=0.0, min_open=True), default=5.0, show_default=True,
              help="Seconds of run time between two faults; each lasts 70 % of it.")
@click.option("--kinds", default="drop,partition,delay,kill", show_default=True,
              help=f"Comma-separated fault kinds among {', '.join(CHAOS_KINDS)} (jitter: real time only).")
@click.option("--duration", type=click.FloatRange(min=0.0, min_open=True), required=True,
              help="Seconds of run time the chaos lasts, from the coming step.")
@click.pass_context
def chaos_cmd(ctx: click.Context, seed: int, interval: float, kinds: str, duration: float) -> None:
    chosen = [k.strip() for k in kinds.split(",") if k.strip()]
    bad = [k for k in chosen if k not in CHAOS_KINDS]
    if bad or not chosen:
        raise click.BadParameter(f"unknown kind(s) {bad}; choose among {', '.join(CHAOS_KINDS)}",
                                 param_hint="--kinds")
    with _client(ctx) as client:
        doc = client.status()
        dt, links, n_agents = doc["dt"], [(link["a"], link["b"]) for link in doc["links"]], len(doc["robots"])
        # past the steps the orchestrator may permit before the request lands (lockstep), 0.5 s ahead (real time)
        start = (doc["permit"] + 2 * doc["permit_window"]) * dt if doc["clock"] == "sim" else doc["t"] + 0.5
        if "jitter" in chosen and doc["clock"] == "sim":
            raise PanelError("chaos kind jitter is real time only: a lockstep run delivers every message at its step")
        down: dict[int, list[tuple[float, float]]] = {}  # crashes already scheduled: chaos kills someone else
        for record in doc.get("faults", []):
            entry = record.get("entry", {})
            if record.get("table") == "crashes" and isinstance(entry.get("agent"), int):
                with contextlib.suppress(Refused):
                    down.setdefault(entry["agent"], []).append(entry_times("crashes", entry))
        entries = chaos_schedule(seed=seed, start=start, interval=interval, duration=duration, kinds=chosen,
                                 links=links, n_agents=n_agents, dt=dt, dim=int(doc.get("dim", 2)), down=down)
        if not entries:
            raise PanelError(f"--duration {duration:g} s holds no whole --interval of {interval:g} s")
        _submit(client, entries, "chaos", f"chaos (seed {seed})")


def format_status(doc: dict[str, Any]) -> list[str]:
    """The status document as a few lines of text: robots, links, the faults in force and scheduled."""
    lines = [f"step {doc['step']} of {doc['n_steps']} (t = {doc['t']:g} s, {doc['clock']} clock, "
             f"schedule version {doc['version']})", "",
             f"{'robot':>5} {'state':<6} {'step':>6} {'neighbours':<12} {'recv':>7} {'miss':>5} {'stale':>5} "
             f"{'lost':>5} {'down':>5} {'ahead':>5} {'invalid':>7} {'p50 ms':>7} {'p99 ms':>7} {'error m':>8}"
             + ("  isolated" if shows_isolated(doc) else "")]
    for rid, r in doc["robots"].items():
        c = r.get("counters", {})
        lat = r.get("latency_us") or {}
        # up: its alive token is there; absent: it was, and is out of sight (cut off, or ended) since a step
        state = "down" if r["down"] else ("up" if r.get("alive") else
                                          "absent" if r.get("absent_since_step") is not None else "gone")
        err = r.get("error")
        ahead, invalid = rejections(c) if c else ("-", "-")
        lines.append(
            f"{rid:>5} {state:<6} {r.get('last_step', '-')!s:>6} "
            f"{','.join(map(str, r.get('neighbours', []))):<12} {c.get('received', '-')!s:>7} "
            f"{c.get('missing', '-')!s:>5} {c.get('stale', '-')!s:>5} {c.get('lost', '-')!s:>5} "
            f"{c.get('down', '-')!s:>5} {ahead!s:>5} {invalid!s:>7} "
            f"{lat.get('p50', 0) / 1e3 if lat else 0:>7.2f} {lat.get('p99', 0) / 1e3 if lat else 0:>7.2f} "
            f"{'-' if err is None else f'{err:.4f}':>8}" + (f"  {isolated_text(r)}" if shows_isolated(doc) else ""))
    lines += ["", "links: " + ", ".join(f"{link['a']}-{link['b']} {link['state']}" for link in doc["links"])]
    return lines + fault_lines(doc)


if __name__ == "__main__":  # pragma: no cover
    cli(sys.argv[1:])
