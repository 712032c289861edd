"""A node's bootstrap (floor 3, plumbing): what it needs before the node exists, its scenario (a file checked
against the orchestrator's, or the orchestrator's own, :func:`resolve_scenario`) and, in a secure run, its
access-control list (:func:`node_access`).

It may import the standard library, Zenoh, :mod:`bus.keys`, :mod:`bus.net`, :mod:`bus.process`,
:mod:`bus.query`, :mod:`bus.security`, :mod:`bus.wire` and ``experiment.scenario``.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import replace
from typing import Any

import zenoh

from bus import keys, query, security, wire
from bus.net import NetOptions, closing, local_endpoint, open_session
from bus.process import NodeError
from experiment.scenario import Scenario, ScenarioError, load, loads


def scenario_digest(text: str) -> str:
    """The sha256 of a scenario's text: how processes on other hosts agree they run the same scenario."""
    return hashlib.sha256(text.encode()).hexdigest()


def fetch_scenario(session: zenoh.Session, namespace: str, timeout: float, *, have_file: bool = False,
                   secure: bool = False) -> dict[str, Any]:
    """The scenario the orchestrator serves on ``<ns>/scenario``: ``{"text", "sha256", "robot", "source"}``.

    Raises
    ------
    NodeError
        When no orchestrator answers within ``timeout`` or the answer is malformed.
    """
    deadline = time.monotonic() + timeout
    while True:
        for answer in query.ask(session, keys.scenario_key(namespace), timeout=min(2.0, timeout)):
            try:
                data = query.decode(answer, "reply").get("data") or {}
            except wire.MessageError as exc:
                raise NodeError(f"the orchestrator's scenario is not a valid reply: {exc}") from exc
            if not all(isinstance(data.get(k), str) for k in ("text", "sha256", "source")):
                raise NodeError("the orchestrator's scenario reply lacks text, sha256 or source")
            if scenario_digest(data["text"]) != data["sha256"]:
                raise NodeError("the orchestrator's scenario does not match its own sha256")
            return data
        if time.monotonic() > deadline:
            hint = "" if have_file else "; give SCENARIO, or --connect to the orchestrator"
            if secure:
                hint += ("; in a secure run a TLS handshake that fails is retried silently: check that the "
                         "endpoint is tls/ and that this identity's certificate comes from the run's CA")
            raise NodeError(f"no sign of the orchestrator after {timeout:g} s (nothing answered on "
                            f"{keys.scenario_key(namespace)}{hint})")
        time.sleep(0.2)


def resolve_scenario(session: zenoh.Session, namespace: str, spec: str | None, robot: str | None,
                     timeout: float) -> Scenario:
    """A node's scenario: fetched from the orchestrator (``spec`` None), or ``spec`` checked against it.

    Raises
    ------
    NodeError
        When none is served, it does not parse, or ``spec`` differs from the orchestrator's.
    """
    served = fetch_scenario(session, namespace, timeout, have_file=spec is not None)
    try:
        if spec is None:
            model = robot or (served.get("robot") if served.get("robot") in ("unicycle", "point") else None)
            return loads(served["text"], f"{served['source']} (from the orchestrator)", model)
        sc = load(spec, robot=robot)
    except ScenarioError as exc:
        raise NodeError(str(exc)) from exc
    mine = scenario_digest(sc.text)
    if mine != served["sha256"]:
        raise NodeError(f"{spec} is not the scenario the orchestrator runs (sha256 {mine[:12]}... here, "
                        f"{served['sha256'][:12]}... there); give no SCENARIO to take the orchestrator's")
    return sc


def node_access(net: NetOptions, identity: str, spec: str | None, robot: str | None, timeout: float,
                label: str, *, takes_scenario: bool = True) -> dict[str, Any] | None:
    """A secure node's access-control list (None when the run is not secure).

    The list comes from the scenario: the given file, or (no SCENARIO) the
    orchestrator's, fetched first over a session that may only ask for it
    (:func:`bus.security.bootstrap_acl`). ``takes_scenario`` False (the
    panel): a fetch that fails does not suggest giving a SCENARIO.

    Raises
    ------
    NodeError
        When the file does not load, or the scenario cannot be fetched.
    """
    if net.secure is None:
        return None
    if spec is not None:
        try:
            sc = load(spec, robot=robot)
        except ScenarioError as exc:
            raise NodeError(str(exc)) from exc
    else:
        boot_net = replace(net, listen=(local_endpoint(0, net.scheme),), gossip=False)
        try:
            boot = open_session(boot_net, identity=identity, access=security.bootstrap_acl(net.namespace))
        except (ValueError, zenoh.ZError) as exc:
            raise NodeError(f"cannot open the Zenoh session: {exc}") from exc
        with closing(boot, label):
            served = fetch_scenario(boot, net.namespace, timeout, have_file=not takes_scenario, secure=True)
        try:
            sc = loads(served["text"], f"{served['source']} (from the orchestrator)", robot)
        except ScenarioError as exc:
            raise NodeError(str(exc)) from exc
    return security.acl(identity, net.namespace, security.receivers(sc))
