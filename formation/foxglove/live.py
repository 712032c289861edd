"""A live Foxglove view of a running team: a WebSocket server streaming the export's derived channels.

Floor 5 (the application): the recorder's cache of newest payloads in, Foxglove messages out.

:class:`LiveView` serves, while ``formation run`` runs, the channels that
:func:`formation.foxglove.export.export` writes after it (see that module for their
content and conventions): ``/world/robots``, ``/robots/<i>/estimate``,
``/desired``, ``/links``, ``/errors`` and ``/faults``, with the same schemas
(Foxglove's protobuf ``SceneUpdate`` and ``Log``, JSON ``formation.Errors``)
and the same message builders. Open it in Foxglove with "Open connection",
Foxglove WebSocket, ``ws://127.0.0.1:8765`` (:attr:`LiveView.url`).

It must not slow the run down:

* It has no Zenoh subscriber of its own and runs no Python on Zenoh's threads:
  a daemon thread of its own wakes ``rate_hz`` times a second and reads the
  newest payloads through ``latest(key)`` (``bus.feed.LatestFeed.latest``: a
  Zenoh ring of one per key): the truth (``keys.truth_key``) and every robot's
  estimate (``keys.estimate_key``). What arrived between two ticks is never
  looked at. The orchestrator subscribes to the estimates only while a client
  shows a channel drawn from them (``want_estimates``).
* A tick whose payloads are all the same objects as the previous tick's is
  skipped (``stats["dropped"]``); a tick with no client subscribed to any
  channel decodes nothing (``stats["idle"]``). A message is built only for a
  channel that a client subscribes to (``Channel.has_sinks()``: foxglove-sdk
  counts a WebSocket client's subscription as a sink, and a channel nobody
  subscribes to has none), and a robot's estimate channel is rebuilt only when
  its payload or its down state changed. A tick's work is therefore bounded:
  N + 1 decodes (each payload once), four messages of O(N) entities, estimate
  messages of at most :data:`MAX_ESTIMATE_ENTITIES_PER_TICK` markers in all
  (beyond that the estimate channels take turns) and at most
  :data:`MAX_FAULTS_PER_TICK` fault logs.
* :meth:`LiveView.add_fault` only appends to a queue; the thread logs it.

Differences from the export, all because the view sees only the newest
messages: every message is stamped with the truth message's run time
``round(t * 1e9)`` ns (a fault with its own step's time); the estimate shown
for robot i is its newest one, whatever step it is of; the estimation error
is the maximum over the robots that have published an estimate and are not
down at the truth's step (null when there is none), the centroid and
formation errors use the truth and ``scenario.desired(t)``. The desired
centroid path (entity ``centroid-path`` on ``/desired``) is sent with the
first ``/desired`` message after each new subscription to it, and a new
subscriber to ``/faults`` gets the last :data:`MAX_FAULT_HISTORY` fault
logs again (Foxglove's WebSocket protocol keeps no message for late
subscribers). Every message that fails :mod:`bus.wire`'s validation is
skipped and counted (``stats["rejected"]``).

The server listens on loopback by default. foxglove-sdk's server speaks the
Foxglove WebSocket protocol under the subprotocol name ``foxglove.sdk.v1``
(the same protocol as ``foxglove.websocket.v1``, renamed; a client that offers
only the old name is refused with HTTP 400): current Foxglove apps offer both.
"""

from __future__ import annotations

import errno
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import LogChannel, SceneUpdateChannel
from foxglove.websocket import ChannelView, Client, ServerListener

from agents.controller import Desired
from agents.tasks import positions_of_tasks
from bus import keys, wire
from experiment.scenario import Scenario
from formation.faults.log import record_time
from formation.faults.texts import record_text
from formation.foxglove.channels import (
    DESIRED_TOPIC,
    ERRORS_SCHEMA,
    ERRORS_TOPIC,
    FAULTS_TOPIC,
    FDI_EVENTS_TOPIC,
    FDI_SCHEMA,
    FDI_TOPIC,
    LINKS_TOPIC,
    ROBOTS_TOPIC,
    _ns,
    _stamp,
    errors_json,
    estimate_topic,
    fault_log,
    fdi_json,
    fdi_log,
    fold_fdi_flag,
)
from formation.foxglove.export import exported_steps
from formation.foxglove.scene import Scene
from formation.results import metrics

__all__ = ["MAX_ESTIMATE_ENTITIES_PER_TICK", "MAX_FAULTS_PER_TICK", "MAX_FAULT_HISTORY", "LiveView"]

#: At most this many queued faults are logged per tick (the rest wait for the next ticks).
MAX_FAULTS_PER_TICK = 256
#: At most this many estimate markers (N per ``/robots/<i>/estimate`` message) are built per tick: up to
#: N = 22 every estimate channel is sent every tick; beyond, they take turns (N = 50: 10 a tick, each at 2 Hz).
MAX_ESTIMATE_ENTITIES_PER_TICK = 500
#: The fault logs a new ``/faults`` subscriber gets again (the newest ones).
MAX_FAULT_HISTORY = 1000
#: stop() waits this long for the thread to finish its tick [s].
_JOIN_TIMEOUT_S = 5.0
#: ... and this long for the listening socket to close [s].
_CLOSE_TIMEOUT_S = 2.0


def _listening(host: str, port: int) -> bool:
    """Whether something still listens on ``host:port``: a bind there fails with EADDRINUSE (no connection made)."""
    try:
        addrs = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError:
        return False
    for family, kind, proto, _, addr in addrs:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    return True
    return False


def _team_offsets(des: Desired) -> np.ndarray:
    """The offsets (N, n) of a re-planned team's desired tasks.

    Raises
    ------
    RuntimeError
        If ``des`` has none (:meth:`experiment.scenario.Scenario.desired_team` always gives them).
    """
    if des.offsets is None:
        raise RuntimeError("the re-planned team's desired tasks carry no offsets (Scenario.desired_team gives them)")
    return des.offsets


class _Listener(ServerListener):
    """foxglove-sdk's server listener: notes new subscriptions (called on the SDK's threads: no other work).

    An unsubscription needs no note: a channel nobody subscribes to has no sink and is not served
    (but the SDK calls ``on_unsubscribe`` and logs an error when it is missing). The protocol's other
    callbacks keep its do-nothing defaults: the server advertises no capability that would call them.
    """

    def __init__(self, view: LiveView) -> None:
        self._view = view

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self._view._subscribed(str(channel.topic))

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        pass


class LiveView:
    """A Foxglove WebSocket server streaming a running team's derived channels.

    Parameters
    ----------
    scenario : Scenario
        The run's scenario: N, n, dt, the desired centroid and formation.
    namespace : str
        The run's Zenoh namespace (the keys are built with :mod:`bus.keys`).
    latest : callable
        ``latest(key) -> bytes | None``: the newest payload put on a key
        (``bus.feed.LatestFeed.latest``). Called from the view's thread only.
    schedule : callable, optional
        ``schedule() -> Scenario``: the scenario with the fault tables in force
        (the orchestrator's ``desk.scenario``); the link states and the down
        robots come from its schedule at the truth's step. Default: ``scenario``.
    host, port : str, int
        Where the server listens (default loopback, 8765); ``port=0`` picks a
        free port (:attr:`port` tells which).
    rate_hz : float
        Ticks per second (> 0).
    want_estimates : callable, optional
        ``want_estimates(on)``: called from the view's thread when a client starts (True) or stops (False)
        showing a channel drawn from the estimates, so the caller subscribes to them only meanwhile.

    Call :meth:`start` once, :meth:`stop` when the run ends (idempotent),
    :meth:`add_fault` for each ``faults.jsonl`` record. :attr:`stats` counts
    ticks and messages.
    """

    def __init__(self, scenario: Scenario, namespace: str, latest: Callable[[str], bytes | None],
                 schedule: Callable[[], Scenario] | None = None, *, host: str = "127.0.0.1", port: int = 8765,
                 rate_hz: float = 10.0, want_estimates: Callable[[bool], None] | None = None) -> None:
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a finite number > 0; got {rate_hz!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port must be an int in 0..65535; got {port!r}")
        self.scenario = scenario
        self.namespace = keys.validate_namespace(namespace)
        self.host = host
        self._requested_port = port
        self._port = port
        self.rate_hz = float(rate_hz)
        self._latest = latest
        self._schedule = schedule
        self._want_estimates = want_estimates
        self._estimates_wanted = False
        n = scenario.n_agents
        self._n, self._dim = n, scenario.dim
        self._unicycle = scenario.world.robot == "unicycle"  # headings matter (point robots carry zeros)
        self._truth_key = keys.truth_key(namespace)
        self._estimate_keys = [keys.estimate_key(namespace, i) for i in range(1, n + 1)]
        self._scene = Scene(scenario, scenario.dim)
        self._path = scenario.desired(scenario.times()[exported_steps(scenario.n_steps + 1)]).sigma1
        self._topics = [ROBOTS_TOPIC, *(estimate_topic(i) for i in range(1, n + 1)), DESIRED_TOPIC, LINKS_TOPIC,
                        ERRORS_TOPIC, FAULTS_TOPIC]
        # The channels drawn from the robots' estimates (the errors' estimation error, the FDI residuals too)
        self._estimate_topics = frozenset({*(estimate_topic(i) for i in range(1, n + 1)), ERRORS_TOPIC, FDI_TOPIC})
        # Fault detection: the robots' z from their newest estimates on /fdi, their events on /fdi/events
        # (queued by add_fdi, as faults are) and who is isolated or excluded on the scene.
        self._fdi_on = scenario.fdi is not None
        if self._fdi_on:
            self._topics += [FDI_TOPIC, FDI_EVENTS_TOPIC]
        # [resilience] blocklist: the robots' "blocklisted" events (add_fdi) give the scene's red ring once F + 1
        # robots blocklisted a robot (formation.foxglove.channels.fold_fdi_flag); no /fdi channels of their own
        res = scenario.resilience
        self._blocklist_on = res is not None and res.blocklist
        self._quorum = res.f + 1 if res is not None else 1
        self._blockers: dict[int, set[int]] = {}
        self._fdi_events: deque[Any] = deque()
        self._fdi_history: deque[tuple[int, str, int]] = deque(maxlen=MAX_FAULT_HISTORY)
        self._flags: dict[int, str] = {}
        self._z_cache: list[np.ndarray | None] = [None] * n

        self._lock = threading.Lock()  # start / stop, and the subscriptions the listener notes
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._started = False
        self._stopped = False
        # Topics subscribed to since the view last sent them everything, with a count of subscriptions
        # (a subscription during a tick is not taken as served by it).
        self._fresh: dict[str, int] = {}

        self._faults: deque[dict[str, Any]] = deque()
        self._fault_history: deque[tuple[int, str, int]] = deque(maxlen=MAX_FAULT_HISTORY)
        self._fault_lines = 0

        # The previous tick's payloads (compared by identity: the recorder stores a new bytes per sample).
        self._last_truth: bytes | None = None
        self._last_estimates: list[bytes | None] = [None] * n
        self._truth_cache: tuple[bytes, tuple[int, float, np.ndarray, np.ndarray] | None] | None = None
        self._estimate_cache: list[tuple[bytes, np.ndarray | None] | None] = [None] * n
        self._sent_estimate: list[tuple[bytes | None, bool] | None] = [None] * n
        self._estimate_cursor = 0  # where the next tick's round of estimate channels starts
        self._estimates_deferred = False  # the budget left estimate channels for the next tick

        self._counts: dict[str, int] = dict.fromkeys(
            ("ticks", "dropped", "idle", "deferred", "rejected", "faults", "faults_rejected", "errors"), 0)
        self._messages: dict[str, int] = dict.fromkeys(self._topics, 0)
        self._cpu_s = 0.0
        self._started_at: float | None = None
        self.last_error: str | None = None

    # ------------------------------------------------------------------ public

    def start(self) -> None:
        """Start the server and the thread.

        Raises
        ------
        RuntimeError
            If started before, or the server cannot listen (the port is in use).
        """
        with self._lock:
            if self._started or self._stopped:
                raise RuntimeError("LiveView can be started once, and not after stop()")
            self._started = True
            # A context of our own (nothing else logs to the view, nor the view elsewhere), kept alive with
            # the view: the server advertises nothing once its Python context object is gone.
            ctx = self._ctx = foxglove.Context()
            try:
                self._server = foxglove.start_server(name=f"zenoh-formation {self.scenario.name}", host=self.host,
                                                     port=self._requested_port, server_listener=_Listener(self),
                                                     context=ctx)
            except RuntimeError as exc:
                self._stopped = True
                raise RuntimeError(f"cannot start the Foxglove server on {self.host}:{self._requested_port}: "
                                   f"{exc}") from exc
            self._port = int(self._server.port)
            self._robots_ch = SceneUpdateChannel(ROBOTS_TOPIC, context=ctx)
            self._estimate_ch = [SceneUpdateChannel(estimate_topic(i), context=ctx) for i in range(1, self._n + 1)]
            self._desired_ch = SceneUpdateChannel(DESIRED_TOPIC, context=ctx)
            self._links_ch = SceneUpdateChannel(LINKS_TOPIC, context=ctx)
            self._errors_ch = foxglove.Channel(ERRORS_TOPIC, schema=ERRORS_SCHEMA, message_encoding="json",
                                               context=ctx)
            self._faults_ch = LogChannel(FAULTS_TOPIC, context=ctx)
            self._channels: list[tuple[str, Any]] = [
                (ROBOTS_TOPIC, self._robots_ch), *zip(self._topics[1:self._n + 1], self._estimate_ch, strict=True),
                (DESIRED_TOPIC, self._desired_ch), (LINKS_TOPIC, self._links_ch), (ERRORS_TOPIC, self._errors_ch),
                (FAULTS_TOPIC, self._faults_ch)]
            if self._fdi_on:
                self._fdi_ch = foxglove.Channel(FDI_TOPIC, schema=FDI_SCHEMA, message_encoding="json", context=ctx)
                self._fdi_events_ch = LogChannel(FDI_EVENTS_TOPIC, context=ctx)
                self._channels += [(FDI_TOPIC, self._fdi_ch), (FDI_EVENTS_TOPIC, self._fdi_events_ch)]
            self._started_at = time.monotonic()
            self._thread = threading.Thread(target=self._loop, name="foxglove-live", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the thread and the server; the port is closed when it returns. Idempotent.

        foxglove-sdk's ``WebSocketServer.stop()`` returns before its listening
        socket is closed, so this waits (at most 2 s) until the port can be bound again.
        """
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            self._stop.set()
            thread, server = self._thread, self._server
        if thread is not None:
            thread.join(_JOIN_TIMEOUT_S)
        if server is not None:
            server.stop()
            deadline = time.monotonic() + _CLOSE_TIMEOUT_S
            while _listening(self.host, self._port) and time.monotonic() < deadline:
                self._stop.wait(0.005)  # set: a bounded poll, not a wait for the event

    def add_fault(self, record: dict[str, Any]) -> None:
        """Queue one ``faults.jsonl`` record for ``/faults`` (cheap: any thread may call it)."""
        if not self._stopped:
            self._faults.append(record)

    def add_fdi(self, event: Any) -> None:
        """Queue one FDI event (``agents.fdi.FdiEvent``) for ``/fdi/events`` and the scene (cheap)."""
        if not self._stopped and (self._fdi_on or self._blocklist_on):
            self._fdi_events.append(event)

    @property
    def port(self) -> int:
        """The port the server listens on (after :meth:`start`; the requested one before)."""
        return self._port

    @property
    def url(self) -> str:
        """The address to open in Foxglove: ``ws://HOST:PORT``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self._port}"

    @property
    def stats(self) -> dict[str, Any]:
        """A snapshot of the counters.

        ``ticks`` run; ``dropped``: ticks skipped because no payload had changed; ``idle``: ticks with no
        subscriber or no truth yet; ``rejected``: payloads that failed validation; ``faults``: records taken
        from the queue (``faults_rejected``: those without a usable time); ``errors``: ticks that raised
        (:attr:`last_error`); ``messages``: messages logged per topic; ``cpu_s``: the thread's CPU time
        spent in ticks; ``elapsed_s``: wall time since :meth:`start` [s].
        """
        out: dict[str, Any] = dict(self._counts)
        out["messages"] = dict(self._messages)
        out["cpu_s"] = self._cpu_s
        out["elapsed_s"] = time.monotonic() - self._started_at if self._started_at is not None else 0.0
        return out

    # ------------------------------------------------------------------ the listener's side

    def _subscribed(self, topic: str) -> None:
        with self._lock:
            self._fresh[topic] = self._fresh.get(topic, 0) + 1

    def _served(self, fresh: dict[str, int], topics: set[str]) -> None:
        """Forget ``topics`` of a tick's ``fresh``, unless subscribed to again since."""
        with self._lock:
            for topic in topics:
                if topic in fresh and self._fresh.get(topic) == fresh[topic]:
                    del self._fresh[topic]

    # ------------------------------------------------------------------ the thread

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        while True:
            deadline += period
            now = time.monotonic()
            if deadline < now:  # a slow tick: go on from now, do not burst to catch up
                deadline = now
            if self._stop.wait(deadline - now):
                return
            t0 = time.thread_time()
            try:
                self._tick()
            except Exception as exc:  # a bug must not end the view, nor the run: counted and kept
                self._counts["errors"] += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            self._cpu_s += time.thread_time() - t0

    def _log(self, channel: Any, topic: str, msg: Any, ns: int) -> None:
        channel.log(msg, log_time=ns)
        self._messages[topic] += 1

    def _tick(self) -> None:
        self._counts["ticks"] += 1
        subscribed = {topic for topic, ch in self._channels if ch.has_sinks()}
        with self._lock:
            fresh = {topic: count for topic, count in self._fresh.items() if topic in subscribed}
        self._log_faults(FAULTS_TOPIC in subscribed, FAULTS_TOPIC in fresh)
        self._served(fresh, {FAULTS_TOPIC})
        if self._fdi_on:
            self._log_fdi_events(FDI_EVENTS_TOPIC in subscribed, FDI_EVENTS_TOPIC in fresh)
            self._served(fresh, {FDI_EVENTS_TOPIC})
        elif self._blocklist_on:
            for _ in range(min(len(self._fdi_events), MAX_FAULTS_PER_TICK)):
                fold_fdi_flag(self._flags, self._fdi_events.popleft(), self._blockers, self._quorum)

        if self._want_estimates is not None:  # the estimates reach the orchestrator only while shown
            need = bool(subscribed & self._estimate_topics)
            if need != self._estimates_wanted:
                self._estimates_wanted = need
                self._want_estimates(need)
        truth = self._latest(self._truth_key)
        estimates = [self._latest(k) for k in self._estimate_keys]
        changed = truth is not self._last_truth or any(
            p is not q for p, q in zip(estimates, self._last_estimates, strict=True))
        self._last_truth, self._last_estimates = truth, estimates
        data_topics = subscribed - {FAULTS_TOPIC, FDI_EVENTS_TOPIC}
        if not changed and not (fresh.keys() - {FAULTS_TOPIC, FDI_EVENTS_TOPIC}) and not self._estimates_deferred:
            self._counts["dropped"] += 1
            return
        if not data_topics or truth is None:
            self._counts["idle"] += 1
            return
        decoded = self._decode_truth(truth)
        if decoded is None:
            return
        step, t, x, theta = decoded
        ns = _ns(t)
        stamp = _stamp(ns)
        sc = self.scenario
        state = (self._schedule() if self._schedule is not None else sc).schedule.state_at(sc.time(step))
        down = state.down
        arrays = [self._decode_estimate(i, p) for i, p in enumerate(estimates)]

        scene = self._scene
        flags = self._flags if self._fdi_on or self._blocklist_on else None
        excluded = frozenset(j - 1 for j, f in self._flags.items() if f == "excluded")
        if ROBOTS_TOPIC in data_topics:
            self._log(self._robots_ch, ROBOTS_TOPIC,
                      scene.robots(x, down, stamp, theta if self._unicycle else None, flags), ns)
        self._log_estimates(estimates, arrays, down, data_topics, fresh, stamp, ns)
        if DESIRED_TOPIC in data_topics or ERRORS_TOPIC in data_topics:
            des = sc.desired_team(t, excluded)
            members = None
            if excluded:
                members = np.ones(self._n, dtype=bool)
                members[sorted(excluded)] = False
            if DESIRED_TOPIC in data_topics:
                path = self._path if DESIRED_TOPIC in fresh else None
                places = positions_of_tasks(des.sigma1, des.sigma2) if members is None else \
                    np.where(members[:, None], des.sigma1 + _team_offsets(des), np.nan)
                self._log(self._desired_ch, DESIRED_TOPIC, scene.desired(des.sigma1, places, stamp, path), ns)
            if ERRORS_TOPIC in data_topics:
                team = range(self._n) if members is None else np.flatnonzero(members)
                live = [a for i, a in enumerate(arrays) if a is not None and (i + 1) not in down and i in team]
                est_err = (max(float(np.linalg.norm(a[team] - x[team])) for a in live) if live else math.nan)
                s2 = des.sigma2 if members is None else metrics.team_sigma2(_team_offsets(des)[None], members)[0]
                errs = metrics.team_errors(x[None], np.zeros((1, self._n, self._n, self._dim)), des.sigma1[None],
                                           s2[None], None if members is None else members[None])
                self._log(self._errors_ch, ERRORS_TOPIC, errors_json(t, est_err, float(errs["centroid_error"][0]),
                                                                     float(errs["formation_error"][0])), ns)
        if self._fdi_on and FDI_TOPIC in data_topics:
            z = np.array([zi if zi is not None else np.full(self._n, np.nan) for zi in self._z_cache])
            self._log(self._fdi_ch, FDI_TOPIC, fdi_json(t, z, [j for j, f in self._flags.items() if f == "isolated"],
                                                        [j for j, f in self._flags.items() if f == "excluded"]), ns)
        if LINKS_TOPIC in data_topics:
            self._log(self._links_ch, LINKS_TOPIC, scene.links(x, state, stamp), ns)
        self._served(fresh, data_topics)

    def _log_estimates(self, estimates: list[bytes | None], arrays: list[np.ndarray | None], down: frozenset[int],
                       subscribed: set[str], fresh: dict[str, int], stamp: Any, ns: int) -> None:
        """The estimate channels whose payload or down state changed (or newly subscribed), round robin.

        At most :data:`MAX_ESTIMATE_ENTITIES_PER_TICK` markers (N per channel, at least one channel) a tick;
        the channels left over stay changed and go first on the next ticks.
        """
        n = self._n
        for idx in range(n):
            if self._topics[1 + idx] in fresh:
                self._sent_estimate[idx] = None  # a new subscriber: send it whatever it shows
        budget = max(1, MAX_ESTIMATE_ENTITIES_PER_TICK // n)
        start = self._estimate_cursor
        for offset in range(n):
            idx = (start + offset) % n
            topic = self._topics[1 + idx]
            if topic not in subscribed:
                continue
            is_down = (idx + 1) in down
            prev = self._sent_estimate[idx]
            if prev is not None and prev[0] is estimates[idx] and prev[1] == is_down:
                continue
            if budget == 0:
                self._estimate_cursor = idx
                self._estimates_deferred = True
                self._counts["deferred"] += 1
                return
            budget -= 1
            self._sent_estimate[idx] = (estimates[idx], is_down)
            self._log(self._estimate_ch[idx], topic, self._scene.estimate(None if is_down else arrays[idx], stamp),
                      ns)
        self._estimate_cursor = start
        self._estimates_deferred = False

    def _decode_truth(self, payload: bytes) -> tuple[int, float, np.ndarray, np.ndarray] | None:
        cached = self._truth_cache
        if cached is not None and cached[0] is payload:
            return cached[1]
        try:
            msg = wire.decode(payload, kind="truth", n_agents=self._n)
            x, theta = wire.truth_arrays(msg)
            if x.shape[1] != self._dim:
                raise wire.MessageError("shape", f"truth of dimension {x.shape[1]}, the scenario's is {self._dim}")
        except wire.MessageError:
            self._counts["rejected"] += 1  # once per payload: the failure is cached too
            self._truth_cache = (payload, None)
            return None
        out = (int(msg["step"]), float(msg["t"]), x, theta)
        self._truth_cache = (payload, out)
        return out

    def _decode_estimate(self, idx: int, payload: bytes | None) -> np.ndarray | None:
        if payload is None:
            return None
        cached = self._estimate_cache[idx]
        if cached is not None and cached[0] is payload:
            return cached[1]
        try:
            est = wire.decode_estimate(payload, sender=idx + 1, n_agents=self._n, dim=self._dim)
            array: np.ndarray | None = est.array
            if est.fdi is not None:
                self._z_cache[idx] = est.fdi.z
        except wire.MessageError:
            self._counts["rejected"] += 1
            array = None
        self._estimate_cache[idx] = (payload, array)
        return array

    def _log_fdi_events(self, subscribed: bool, fresh: bool) -> None:
        if fresh:  # a new subscriber: the history first
            for ns, text, line in list(self._fdi_history):
                self._log(self._fdi_events_ch, FDI_EVENTS_TOPIC, fdi_log(ns, text, line), ns)
        for _ in range(min(len(self._fdi_events), MAX_FAULTS_PER_TICK)):
            e = self._fdi_events.popleft()
            fold_fdi_flag(self._flags, e)
            ns = _ns(self.scenario.time(e.step))
            text = e.sentence()
            self._fdi_history.append((ns, text, len(self._fdi_history) + 1))
            if subscribed:
                self._log(self._fdi_events_ch, FDI_EVENTS_TOPIC, fdi_log(ns, text, len(self._fdi_history)), ns)

    def _log_faults(self, subscribed: bool, fresh: bool) -> None:
        if fresh:  # a new subscriber: the history first (the queued ones follow, as new)
            for ns, text, line in list(self._fault_history):
                self._log(self._faults_ch, FAULTS_TOPIC, fault_log(ns, text, "faults.jsonl", line), ns)
        for _ in range(min(len(self._faults), MAX_FAULTS_PER_TICK)):
            rec = self._faults.popleft()
            self._fault_lines += 1
            try:
                t = record_time(rec, self.scenario)
                text = record_text(rec)
            except (AttributeError, KeyError, TypeError, ValueError):
                self._counts["faults_rejected"] += 1
                continue
            ns = _ns(t)
            self._fault_history.append((ns, text, self._fault_lines))
            self._counts["faults"] += 1
            if subscribed:
                self._log(self._faults_ch, FAULTS_TOPIC, fault_log(ns, text, "faults.jsonl", self._fault_lines), ns)
