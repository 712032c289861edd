"""The panel's side of the conversation with a run's orchestrator: find the run, send requests.

Floor 5 (the application). Used by the one-shot commands and scripts of
``formation panel`` (:mod:`formation.panel`) and by the live terminal panel
(:mod:`formation.panel_tui`). It talks only to the orchestrator's
``<ns>/panel`` queryable.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import click
import zenoh

from bus import keys, security, wire
from bus.liveliness import TokenWatch
from bus.net import NetOptions, closing, open_session
from bus.node import NodeError, node_access

__all__ = ["REQUEST_TIMEOUT_S", "PanelClient", "PanelError", "connect", "find_run", "parse_groups"]


#: How long a one-shot command waits for the orchestrator to answer [s].
REQUEST_TIMEOUT_S = 10.0


class PanelError(Exception):
    """An expected failure of the panel (no run, refused request): one line."""


class PanelClient:
    """Requests to a run's orchestrator over its ``<ns>/panel`` queryable."""

    def __init__(self, session: zenoh.Session, namespace: str, timeout: float = REQUEST_TIMEOUT_S,
                 identity: str = security.PANEL) -> None:
        self.session, self.ns, self.timeout, self.identity = session, namespace, timeout, identity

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

    def status(self) -> dict[str, Any]:
        """The orchestrator's status document, from its read-only ``<ns>/status`` queryable."""
        return self._ask(keys.orchestrator_status_key(self.ns), "status")["data"]

    def _ask(self, key: str, what: str, payload: bytes | None = None) -> dict[str, Any]:
        """The orchestrator's decoded reply on ``key``; one-line errors name ``what`` was asked."""
        for reply in self.session.get(key, payload=payload, timeout=self.timeout):
            if reply.ok is None:
                continue
            try:
                return wire.decode(reply.ok.payload.to_bytes(), kind="reply")
            except wire.MessageError as exc:
                raise PanelError(f"the orchestrator's {what} is not a reply: {exc}") from exc
        raise PanelError(f"no answer from the orchestrator on {key} within {self.timeout:g} s "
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
        raise PanelError(f"{where}{info_path}: cannot read it ({exc}); give --run DIR of a running "
                         "`formation run`, or --connect ENDPOINT and --namespace") from exc
    if info.get("state") != "running":
        raise PanelError(f"{run_dir}: the run is not running (state {info.get('state')!r})")
    if info.get("secure") and net.secure is None:
        raise PanelError(f"{run_dir}: the run is secure: give --secure DIR, a directory holding ca.pem and "
                         "the panel's identity (panel.pem, panel.key)")
    endpoint, namespace = info.get("endpoint"), info.get("namespace")
    if not isinstance(endpoint, str) or not isinstance(namespace, str):
        raise PanelError(f"{info_path}: no endpoint or namespace yet (the run is starting; try again)")
    return replace(net, namespace=namespace, connect=(endpoint,), gossip=False)


@contextmanager
def connect(net: NetOptions, run_dir: Path | None = None, timeout: float = REQUEST_TIMEOUT_S,
            identity: str = security.PANEL) -> Iterator[PanelClient]:
    """A session joined to the run, once its orchestrator is seen; yields a :class:`PanelClient`.

    In a secure run the session holds ``identity`` (``panel``, or ``observer``:
    status only) and its access-control list, built from the scenario the
    orchestrator serves.
    """
    target = _run_target(run_dir, net)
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
        yield PanelClient(session, target.namespace, timeout, identity)


def parse_groups(groups: tuple[str, ...]) -> list[list[int]]:
    """``("1,2", "3,4,5")`` -> ``[[1, 2], [3, 4, 5]]``."""
    out = []
    for text in groups:
        try:
            out.append([int(v) for v in text.split(",") if v.strip()])
        except ValueError as exc:
            raise click.BadParameter(f"{text!r} is not a comma-separated list of robot ids") from exc
    return out
