"""The panel's side of the conversation with a run's orchestrator: find the run, send requests.

Floor 5 (the application). Used by the one-shot commands and scripts of
``formation panel`` (:mod:`formation.panel.commands`) and by the live terminal panel
(:mod:`formation.panel.tui`). It talks only to the orchestrator's
``<ns>/panel`` queryable.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import click
import zenoh

from bus import keys, query, security, wire
from bus.liveliness import TokenWatch
from bus.net import NetOptions, closing, open_session
from bus.node import CONTROL_MAX_BYTES, NodeError, node_access
from formation.faults.desk import phase
from formation.faults.texts import describe_fault  # the panel's name for it too (its __all__)

__all__ = ["REQUEST_TIMEOUT_S", "PanelClient", "PanelError", "RunEnd", "connect", "describe_fault", "fault_lines",
           "find_run", "isolated_text", "lie_args", "parse_groups", "rejections", "shows_isolated", "wait_for_run"]


#: How long a one-shot command waits for the orchestrator to answer [s].
REQUEST_TIMEOUT_S = 10.0


class PanelError(Exception):
    """An expected failure of the panel (no run, refused request): one line."""


@dataclass(frozen=True)
class RunEnd:
    """How a watched run ended: the orchestrator's ``stop`` reason (``completed``, ``interrupted``,
    ``failed: ...``; None if it was not seen), and whether its orchestrator has left since."""

    reason: str | None
    gone: bool

    def describe(self, run_dir: Path | None = None, n_steps: int | None = None, last_step: int | None = None
                 ) -> str:
        """``the run completed at step 1200 of 1200``, ``the run was interrupted at step 566 of 1200``, ...

        Once the orchestrator has left, ``run_dir``'s run.json (when known) gives the final state and step.
        """
        reason, step = self.reason, last_step
        if self.gone and run_dir is not None:
            try:
                info = json.loads((run_dir / "run.json").read_text())
                reason = reason or info.get("state")
                step = info.get("last_step", step)
            except (OSError, ValueError):
                pass
        if reason == "completed" and n_steps is not None:
            step = n_steps
        how = ("completed" if reason == "completed" else "was interrupted" if reason == "interrupted"
               else f"failed ({reason.removeprefix('failed: ')})" if reason and reason.startswith("failed")
               else "ended (its orchestrator left without a word)" if reason is None else f"ended ({reason})")
        where = f" at step {step} of {n_steps}" if step is not None and n_steps is not None else ""
        return f"the run {how}{where}"


class PanelClient:
    """Requests to a run's orchestrator over its ``<ns>/panel`` queryable."""

    def __init__(self, session: zenoh.Session, namespace: str, timeout: float = REQUEST_TIMEOUT_S,
                 identity: str = security.PANEL, run_dir: Path | None = None) -> None:
        self.session, self.ns, self.timeout, self.identity = session, namespace, timeout, identity
        self.run_dir = run_dir  # the run's directory when known (its run.json says how it ended)
        self._control: Any = None  # watch_run(): the orchestrator's control messages, and its alive token
        self._alive: TokenWatch | None = None
        self._stop_reason: str | None = None

    def watch_run(self) -> None:
        """Start noticing the run's end (:meth:`run_end`): the orchestrator's ``stop``, its alive token."""
        if self._control is None:
            self._control = self.session.declare_subscriber(keys.control_key(self.ns),
                                                            zenoh.handlers.RingChannel(8))
            self._alive = TokenWatch(self.session, keys.token_key(self.ns, "alive", keys.ORCHESTRATOR_ROLE))

    def run_end(self) -> RunEnd | None:
        """None while the run goes on (after :meth:`watch_run`); else how it ended."""
        if self._control is None or self._alive is None:
            return None
        while (sample := self._control.handler.try_recv()) is not None:
            try:
                msg = wire.decode(sample.payload.to_bytes(), kind="control", max_bytes=CONTROL_MAX_BYTES)
            except wire.MessageError:
                continue
            if msg["cmd"] == "stop":
                self._stop_reason = str(msg.get("reason") or "stopped")
        gone = bool(self._alive.left)
        return RunEnd(self._stop_reason, gone) if self._stop_reason is not None or gone else None

    def close(self) -> None:
        """Undeclare what :meth:`watch_run` declared (before the session closes)."""
        if self._control is not None:
            self._control.undeclare()
            self._control = None
        if self._alive is not None:
            self._alive.close()
            self._alive = None

    def request(self, op: str, **args: Any) -> dict[str, Any]:
        """The orchestrator's decoded reply (``ok``, ``reason``, ``step``, ``data``).

        Raises
        ------
        PanelError
            If nothing answers within the timeout, or the answer is not a reply.
        """
        if self.identity == security.OBSERVER:
            raise PanelError(f"{op}: the observer identity may only read the status (the orchestrator's "
                             "access-control list denies it every request); use the panel identity")
        return self._ask(keys.panel_key(self.ns), "answer", wire.encode_request(op, **args))

    def status(self, timeout: float | None = None) -> dict[str, Any]:
        """The orchestrator's status document, from its read-only ``<ns>/status`` queryable."""
        return self._ask(keys.orchestrator_status_key(self.ns), "status", timeout=timeout)["data"]

    def _ask(self, key: str, what: str, payload: bytes | None = None, timeout: float | None = None
             ) -> dict[str, Any]:
        """The orchestrator's decoded reply on ``key``; one-line errors name ``what`` was asked."""
        timeout = self.timeout if timeout is None else timeout
        for answer in query.ask(self.session, key, payload=payload, timeout=timeout):
            try:
                return query.decode(answer, "reply")
            except wire.MessageError as exc:
                raise PanelError(f"the orchestrator's {what} is not a reply: {exc}") from exc
        raise PanelError(f"no answer from the orchestrator on {key} within {timeout:g} s "
                         "(is the run still going?)")

    def wait_step(self, step: int, timeout: float, poll: float = 0.1) -> int:
        """Block until the run reaches ``step``; returns the step it is at."""
        deadline = time.monotonic() + timeout
        while True:
            now = self.status()["step"]
            if now >= step:
                return now
            if time.monotonic() > deadline:
                raise PanelError(f"the run is at step {now}, not {step}, after {timeout:g} s")
            time.sleep(poll)


def find_run(runs: Path = Path("runs")) -> Path:
    """The run a panel given no ``--run`` joins: of ``runs/latest`` and every ``runs/*/``, the one started last
    that is still running (``formation run --out runs/secure`` is found too); ``runs/latest`` when none is."""
    latest = runs / "latest"
    running = []
    for d in [latest, *(p for p in sorted(runs.glob("*/")) if p.name != "latest")] if runs.is_dir() else []:
        try:
            info = json.loads((d / "run.json").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(info, dict) and info.get("state") == "running":
            running.append((str(info.get("started", "")), d))
    return max(running)[1] if running else latest


class _NotUpYet(PanelError):
    """The run is not up yet (no run.json, no endpoint in it, no run under runs/ running): it may come."""


#: Seconds between two looks at run.json while a panel waits for its run to come up.
RUN_POLL_S = 0.1


def wait_for_run(run_dir: Path | None, net: NetOptions, timeout: float,
                 say: Callable[[str], None] | None = None) -> NetOptions:
    """The panel's network options (:func:`_run_target`), waiting up to ``timeout`` [s] for the run to come up.

    A panel started beside its run (``formation run ... &`` then ``formation panel wait-step K``) may look
    before the run has written its run.json, or its endpoint: it waits, and ``say`` is told once what for.
    A run that has ended (``--run DIR``) or is secure fails at once; on the timeout, the error of the last look.
    """
    deadline = time.monotonic() + timeout
    said = False
    while True:
        try:
            return _run_target(run_dir, net)
        except _NotUpYet as exc:
            if time.monotonic() + RUN_POLL_S > deadline:
                raise PanelError(str(exc)) from exc.__cause__
            if not said and say is not None:
                where = f"{run_dir}/run.json" if run_dir is not None else "a running run under runs/"
                say(f"waiting up to {timeout:g} s for the run to come up ({where})")
                said = True
        time.sleep(RUN_POLL_S)


def _run_target(run_dir: Path | None, net: NetOptions) -> NetOptions:
    """The panel's network options: the run's namespace and the orchestrator's endpoint."""
    if net.connect:
        return replace(net, gossip=False)
    found = run_dir is None
    run_dir = run_dir if run_dir is not None else find_run()
    info_path = run_dir / "run.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as exc:
        where = "no run under runs/ is running, and " if found else ""
        raise _NotUpYet(f"{where}{info_path}: cannot read it ({exc}); give --run DIR of a running "
                        "`formation run`, or --connect ENDPOINT and --namespace") from exc
    if info.get("state") != "running":
        # found by looking under runs/, an earlier run's directory: the one asked for may not have started yet
        error = _NotUpYet if found else PanelError
        raise error(f"{run_dir}: the run is not running (state {info.get('state')!r})")
    if info.get("secure") and net.secure is None:
        raise PanelError(f"{run_dir}: the run is secure: give --secure DIR, a directory holding ca.pem and "
                         "the panel's identity (panel.pem, panel.key)")
    endpoint, namespace = info.get("endpoint"), info.get("namespace")
    if not isinstance(endpoint, str) or not isinstance(namespace, str):
        raise _NotUpYet(f"{info_path}: no endpoint or namespace yet (the run is starting; try again)")
    return replace(net, namespace=namespace, connect=(endpoint,), gossip=False)


@contextmanager
def connect(net: NetOptions, run_dir: Path | None = None, timeout: float = REQUEST_TIMEOUT_S,
            identity: str = security.PANEL, say: Callable[[str], None] | None = None) -> Iterator[PanelClient]:
    """A session joined to the run, once its orchestrator is seen; yields a :class:`PanelClient`.

    A run not up yet is waited for, within ``timeout`` (:func:`wait_for_run`, which tells ``say``). In a
    secure run the session holds ``identity`` (``panel``, or ``observer``: status only) and its
    access-control list, built from the scenario the orchestrator serves.
    """
    target = wait_for_run(run_dir, net, timeout, say)
    try:
        access = node_access(target, identity, None, None, timeout, "panel", takes_scenario=False)
        session = open_session(target, identity=identity, access=access)
    except NodeError as exc:
        raise PanelError(str(exc)) from exc
    except (ValueError, zenoh.ZError) as exc:
        raise PanelError(f"cannot open the panel's Zenoh session: {exc}") from exc
    with closing(session, "panel"):
        watch = TokenWatch(session, keys.token_pattern(target.namespace, "alive"))
        try:
            orchestrator = keys.token_key(target.namespace, "alive", keys.ORCHESTRATOR_ROLE)
            if watch.wait_for({orchestrator}, timeout):
                tls = ("; in a secure run a failed TLS handshake is retried silently: is the endpoint tls/ and "
                       f"is {identity}.pem from the run's CA?" if target.secure is not None else "")
                raise PanelError(f"no run's orchestrator in namespace {target.namespace!r} at "
                                 f"{', '.join(target.connect)} within {timeout:g} s{tls}")
        finally:
            watch.close()
        client = PanelClient(session, target.namespace, timeout, identity,
                             run_dir=None if net.connect else (run_dir or find_run()))
        try:
            yield client
        finally:
            client.close()


def parse_groups(groups: tuple[str, ...]) -> list[list[int]]:
    """``("1,2", "3,4,5")`` -> ``[[1, 2], [3, 4, 5]]``."""
    out = []
    for text in groups:
        try:
            out.append([int(v) for v in text.split(",") if v.strip()])
        except ValueError as exc:
            raise click.BadParameter(f"{text!r} is not a comma-separated list of robot ids") from exc
    return out


#: The panel's lie modes (``[[robot_faults]] kind = "lie"``'s ``mode``, docs/resilience.md "Lie kinds") and the
#: key each one's numbers go to (frozen and accuse take none).
LIE_MODES = ("offset", "drift", "noise", "frozen", "accuse")
LIE_VALUES = {"offset": "offset", "drift": "rate", "noise": "std"}


def lie_args(robot: int, values: list[float], mode: str = "offset", blocks: str | None = None,
             accuse: str | None = None, forge: str | None = None, excuse: float | None = None,
             false_fdi: str | None = None, forge_fdi: str | None = None) -> tuple[dict[str, Any], str]:
    """The ``lie`` request's arguments and its label from the command's words: ``values`` the offset or rate
    (one number per coordinate) or the std (one number), none for ``frozen`` and ``accuse``; ``blocks``
    ``"1,2"`` or ``"all"``; ``accuse`` ``"2,4"``; ``forge`` ``"2:4,5:1"`` (accuser:accused pairs); ``excuse``
    the score it claims for itself; ``false_fdi`` ``"1,2"`` (FDI exclusions it announces); ``forge_fdi``
    ``"1"`` (FDI exclusions it makes up in F + 1 other robots' names). The desk
    checks the rest as the scenario's parser does (one line naming ``robot_faults[i].KEY``).

    Raises
    ------
    ValueError
        With one line naming the option that is malformed.
    """
    if mode not in LIE_MODES:
        raise ValueError(f"lie: --mode {mode} is not one of {', '.join(LIE_MODES)}")
    args: dict[str, Any] = {"robot": robot}
    label = f"lie {robot}"
    if mode != "offset":
        args["mode"] = mode
    key = LIE_VALUES.get(mode)
    if key is None:
        if values:
            raise ValueError(f"lie --mode {mode} takes no numbers; got {' '.join(f'{v:g}' for v in values)}")
    elif key == "std":
        if len(values) != 1:
            raise ValueError(f"lie --mode noise takes one STD [m]; got {len(values)} numbers")
        args["std"] = values[0]
    elif not values:
        raise ValueError(f"lie --mode {mode} takes one number per coordinate ({key})")
    else:
        args[key] = list(values)
    label += "".join(f" {v:g}" for v in values) + ("" if mode == "offset" else f" --mode {mode}")
    if blocks is not None:
        if blocks.strip() == "all":
            args["blocks"] = "all"
        else:
            try:
                args["blocks"] = [int(v) for v in blocks.split(",") if v.strip()]
            except ValueError as exc:
                raise ValueError(f"lie: --blocks {blocks} is not a list of robot ids nor all") from exc
        label += f" --blocks {blocks}"
    if accuse is not None:
        args["accuse"] = _ids("--accuse", accuse)
        label += f" --accuse {accuse}"
    if forge is not None:
        try:
            args["forge"] = [[int(a), int(v)] for a, v in (p.split(":") for p in forge.split(",") if p.strip())]
        except ValueError as exc:
            raise ValueError(f"lie: --forge {forge} is not a list of ACCUSER:ACCUSED robot id pairs") from exc
        label += f" --forge {forge}"
    if excuse is not None:
        args["excuse"] = float(excuse)
        label += f" --excuse {excuse:g}"
    if false_fdi is not None:
        args["false_fdi"] = _ids("--false-fdi", false_fdi)
        label += f" --false-fdi {false_fdi}"
    if forge_fdi is not None:
        args["forge_fdi"] = _ids("--forge-fdi", forge_fdi)
        label += f" --forge-fdi {forge_fdi}"
    if mode == "accuse" and not {"accuse", "forge", "false_fdi", "forge_fdi"} & args.keys():
        raise ValueError("lie --mode accuse needs --accuse or --forge (or --false-fdi, --forge-fdi)")
    return args, label


def _ids(option: str, words: str) -> list[int]:
    """``lie``'s ``"2,4"`` under ``option`` as robot ids (the desk checks that they exist)."""
    try:
        return [int(v) for v in words.split(",") if v.strip()]
    except ValueError as exc:
        raise ValueError(f"lie: {option} {words} is not a list of robot ids") from exc


def shows_isolated(doc: dict[str, Any]) -> bool:
    """Whether the status has an ``isolated`` column: fault detection on, or ``[resilience]`` blocklist."""
    res = doc.get("resilience") or {}
    return bool(doc.get("fdi")) or res.get("mode") in ("blocklist", "both")


def isolated_text(robot: dict[str, Any]) -> str:
    """A robot's fault-detection state for the panel: ``excluded``, ``by 1,2,4`` (who isolated it) or ``-``;
    with ``[resilience]`` blocklist, ``blocklisted by 2,4,5`` (who blocklisted it), else ``accused by 2,4``
    (who accused it)."""
    if robot.get("excluded"):
        return "excluded"
    for key, what in (("blocklisted_by", "blocklisted by "), ("accused_by", "accused by "), ("isolated_by", "by ")):
        by = robot.get(key) or []
        if by:
            return what + ",".join(map(str, by))
    return "-"


def rejections(counters: dict[str, Any]) -> tuple[int, int]:
    """A robot's rejected messages as ``(ahead, invalid)``.

    ``ahead``: refused because their step was more than ``wire.MAX_STEP_AHEAD``
    past the robot's own (``step_ahead``, ``pose_step_ahead``, ...): the robot
    fell behind its world or its neighbours, as on a machine short of CPU.
    ``invalid``: refused for what they hold (malformed, forged, out of order,
    too large), by reason in ``status --json``.
    """
    rejected = counters.get("rejected", {}) or {}
    ahead = sum(n for reason, n in rejected.items() if reason.endswith("step_ahead"))
    return ahead, sum(rejected.values()) - ahead


def fault_lines(doc: dict[str, Any], width: int | None = None) -> list[str]:
    """The faults pane: a count line, then every fault in force and every one scheduled, each one line."""
    t = doc["t"]
    by_phase: dict[str, list[dict[str, Any]]] = {"in force": [], "scheduled": [], "ended": []}
    for f in doc["faults"]:
        by_phase[phase(f["table"], f["entry"], t)].append(f)
    counts = ", ".join(f"{len(v)} {k}" for k, v in by_phase.items() if v) or "none"
    lines = [f"faults: {counts}"]
    for name in ("in force", "scheduled"):
        for f in by_phase[name]:
            note = f["source"] if name == "in force" else f"{f['source']}, scheduled"
            lines.append(f" #{f['id']} {describe_fault(f['table'], f['entry'])} ({note})")
    if width is None:
        return lines
    return [line if len(line) <= width else line[:max(width - 1, 1)] + "…" for line in lines]
