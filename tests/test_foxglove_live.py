"""formation/foxglove/live.py: a LiveView fed real wire messages, read by a Foxglove WebSocket client.

The client is the ``websockets`` package speaking the Foxglove WebSocket
protocol (serverInfo, advertise, subscribe, binary message data). Every wait
has a deadline; nothing sleeps blindly.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import math
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import websockets
from e2e_helpers import wait_until
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from bus import keys, wire
from experiment.scenario import Scenario, load, loads
from formation.foxglove import export as fx
from formation.foxglove.live import MAX_ESTIMATE_ENTITIES_PER_TICK, LiveView

NS = "test/live"
# foxglove-sdk's server names the protocol foxglove.sdk.v1 (the same protocol as foxglove.websocket.v1, renamed;
# offering only the old name is refused); a client offers both, as Foxglove does.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
DEADLINE_S = 20.0
MESSAGE_DATA = 0x01


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load("paper")


class Cache:
    """A fake ``LatestFeed.latest``: the newest payload per key, written by the test."""

    def __init__(self) -> None:
        self.data: dict[str, bytes] = {}

    def latest(self, key: str) -> bytes | None:
        return self.data.get(key)


def team_step(sc: Scenario, k: int, rng: np.random.Generator, publishing: range) -> tuple[np.ndarray,
                                                                                            dict[int, np.ndarray]]:
    """True positions and the estimates of the robots in ``publishing`` at step ``k``."""
    x = sc.initial_positions + 0.01 * k + 0.002 * rng.standard_normal(sc.initial_positions.shape)
    est = {i: x + 0.05 * rng.standard_normal(x.shape) for i in publishing}
    return x, est


def headings(sc: Scenario, k: int) -> np.ndarray:
    """The unicycles' true headings at step ``k`` [rad]: each robot its own, turning with k."""
    return np.linspace(-2.5, 2.5, sc.n_agents) + 0.1 * k


def put_step(cache: Cache, sc: Scenario, k: int, x: np.ndarray, est: dict[int, np.ndarray],
             garbage: dict[int, bytes] | None = None) -> None:
    """Estimates first, the truth last: a tick that reads the new truth (it reads the truth first) sees them all."""
    t = sc.time(k)
    for i, a in est.items():
        cache.data[keys.estimate_key(NS, i)] = wire.encode_estimate(i, k, t, 0, a)
    for i, payload in (garbage or {}).items():
        cache.data[keys.estimate_key(NS, i)] = payload
    cache.data[keys.truth_key(NS)] = wire.encode_truth(k, t, x, headings(sc, k))


def protobuf_class(channel: dict[str, Any]) -> Callable[[bytes], Any]:
    """The message class a protobuf channel's schema (a base64 FileDescriptorSet) describes."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for fd in fx._dependency_order(fds.file):
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"])).FromString


class Client:
    """One Foxglove WebSocket connection: the advertised channels, subscriptions, decoded message data."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.channels: dict[str, dict[str, Any]] = {}
        self.server_info: dict[str, Any] | None = None
        self._sub_topic: dict[int, str] = {}

    async def handshake(self, topics: set[str]) -> None:
        """Read serverInfo and advertise messages until every topic of ``topics`` is advertised."""
        while not topics <= set(self.channels):
            frame = await asyncio.wait_for(self.ws.recv(), DEADLINE_S)
            assert isinstance(frame, str), "a binary frame before the channels were advertised"
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                for ch in msg["channels"]:
                    self.channels[ch["topic"]] = ch

    async def subscribe(self, *topics: str) -> None:
        subs = []
        for n, topic in enumerate(topics, start=len(self._sub_topic) + 1):
            self._sub_topic[n] = topic
            subs.append({"id": n, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def next_message(self, deadline: float) -> tuple[str, int, bytes]:
        """The next message data frame: ``(topic, log_time_ns, payload)``."""
        while True:
            left = deadline - time.monotonic()
            assert left > 0, "no message before the deadline"
            frame = await asyncio.wait_for(self.ws.recv(), left)
            if isinstance(frame, str):
                continue  # status, advertise of a late channel, ...
            assert frame[0] == MESSAGE_DATA, f"unexpected binary opcode {frame[0]:#x}"
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            return self._sub_topic[sub], log_time, frame[13:]


def expected_estimation_error(x: np.ndarray, est: dict[int, np.ndarray], skip: set[int]) -> float:
    return max(float(np.linalg.norm(a - x)) for i, a in est.items() if i not in skip)


def test_live_view_streams_the_derived_channels(paper: Scenario) -> None:
    sc = paper
    n = sc.n_agents
    # The schedule in force: robot 2 down from the start, link 3-4 dropped (what a panel would have applied).
    faulted = sc.with_fault_tables({"crashes": [{"agent": 2, "at": 0.0}],
                                    "faults": [{"link": [3, 4], "kind": "drop", "start": 0.0}]})
    cache = Cache()
    rng = np.random.default_rng(7)
    view = LiveView(sc, NS, cache.latest, schedule=lambda: faulted, port=0, rate_hz=50.0)
    view.start()
    try:
        assert view.port > 0
        assert view.url == f"ws://127.0.0.1:{view.port}"

        async def session() -> None:
            async with websockets.connect(view.url, subprotocols=SUBPROTOCOLS, proxy=None, compression=None,
                                          open_timeout=DEADLINE_S) as ws:
                assert ws.subprotocol in SUBPROTOCOLS
                client = Client(ws)
                wanted = {fx.ROBOTS_TOPIC, *(fx.estimate_topic(i) for i in range(1, n + 1)), "/desired",
                          "/links", "/errors", "/faults"}
                await client.handshake(wanted)
                assert client.server_info is not None
                for topic in wanted:
                    ch = client.channels[topic]
                    assert ch["encoding"] in ("protobuf", "json"), topic
                    assert ch["schemaName"] and ch["schema"], topic
                    assert ch["schemaEncoding"] == ("protobuf" if ch["encoding"] == "protobuf" else "jsonschema")
                assert client.channels["/errors"]["schemaName"] == "formation.Errors"
                assert json.loads(client.channels["/errors"]["schema"]) == fx.ERRORS_SCHEMA
                assert client.channels[fx.ROBOTS_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
                scene_update = protobuf_class(client.channels[fx.ROBOTS_TOPIC])
                log_message = protobuf_class(client.channels["/faults"])
                # Subscribed before there is any data: the path still comes, with the first /desired message.
                await client.subscribe("/errors", fx.ROBOTS_TOPIC, "/links", "/faults", "/desired")
                desired_ids: list[list[str]] = []

                for k in range(6):
                    # Robot 5 publishes from step 1 on; at step 4 robot 3's estimate is garbage; robot 2 is down.
                    x, est = team_step(sc, k, rng, range(1, n + 1) if k else range(1, n))
                    garbage = {3: b"\x93not an estimate"} if k == 4 else {}
                    put_step(cache, sc, k, x, est, garbage)
                    skip = {2, *garbage}
                    if k == 2:
                        view.add_fault({"wall": 0.0, "t": sc.time(2), "step": 2, "event": "apply", "kind": "crash",
                                        "targets": [2], "params": {"warm": True}, "source": "panel", "id": 1,
                                        "table": "crashes"})
                    ns_k = round(sc.time(k) * 1e9)
                    want = {"/errors", fx.ROBOTS_TOPIC, "/links"} | ({"/faults"} if k == 2 else set())
                    deadline = time.monotonic() + DEADLINE_S
                    while want:
                        topic, log_time, payload = await client.next_message(deadline)
                        if topic == "/desired":
                            desired_ids.append([e.id for e in scene_update(payload).entities])
                        if topic not in want or log_time != ns_k:
                            continue  # an older step's message, or a second one of this step
                        want.discard(topic)
                        if topic == "/errors":
                            doc = json.loads(payload)
                            assert set(doc) == {"t", "estimation_error", "centroid_error", "formation_error"}
                            assert doc["t"] == pytest.approx(sc.time(k))
                            assert doc["estimation_error"] == pytest.approx(
                                expected_estimation_error(x, est, skip), rel=1e-12)
                            des = sc.desired(sc.time(k))
                            assert doc["centroid_error"] == pytest.approx(
                                float(np.linalg.norm(des.sigma1 - x.mean(axis=0))), rel=1e-12)
                            assert doc["formation_error"] == pytest.approx(
                                float(np.linalg.norm(des.sigma2 - np.diff(x, axis=0))), rel=1e-12)
                        elif topic == fx.ROBOTS_TOPIC:
                            msg = scene_update(payload)
                            assert [e.id for e in msg.entities] == [f"robot-{i}" for i in range(1, n + 1)]
                            labels = {e.id: e.texts[0].text for e in msg.entities}
                            assert labels["robot-2"] == "2 down" and labels["robot-1"] == "1"
                            body = msg.entities[0].cylinders[0].pose.position
                            assert (body.x, body.y) == pytest.approx(tuple(x[0]))
                            assert body.z == pytest.approx(fx.PLANAR_Z)
                            for e, th in zip(msg.entities, headings(sc, k), strict=True):  # unicycles: headings
                                q = e.arrows[0].pose.orientation
                                assert (q.x, q.y, q.z, q.w) == pytest.approx((0, 0, np.sin(th / 2), np.cos(th / 2)))
                        elif topic == "/links":
                            states = {kv.key: kv.value for kv in scene_update(payload).entities[0].metadata}
                            assert states["3-4"] == "dropped" and states["1-2"] == "down"
                            assert states["4-5"] == "up"
                        else:
                            log = log_message(payload)
                            assert log.message.startswith("robot 2: crash") and log.name == "faults"
                            assert log.file == "faults.jsonl" and log.line == 1

                assert desired_ids[0] == ["centroid-path", "centroid", "formation"]
                assert all(ids == ["centroid", "formation"] for ids in desired_ids[1:])
                assert len(desired_ids) >= 6

        asyncio.run(session())
        stats = view.stats
        assert stats["errors"] == 0, view.last_error
        assert stats["rejected"] == 1  # the garbage estimate, once
        assert stats["faults"] == 1
        assert stats["messages"]["/errors"] >= 6 and stats["messages"][fx.ROBOTS_TOPIC] >= 6
        # Nobody subscribed to the estimates: nothing was built for them.
        assert all(stats["messages"][fx.estimate_topic(i)] == 0 for i in range(1, n + 1))
    finally:
        view.stop()


def test_new_subscribers_get_the_path_estimates_and_fault_history(paper: Scenario,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    sc = paper
    cache = Cache()
    x, est = team_step(sc, 3, np.random.default_rng(1), range(1, sc.n_agents + 1))
    put_step(cache, sc, 3, x, est)
    wants: list[bool] = []  # what the orchestrator is asked: subscribe to the estimates, or drop them
    view = LiveView(sc, NS, cache.latest, port=0, rate_hz=50.0, want_estimates=wants.append)
    view.add_fault({"t": 0.1, "step": 2, "event": "apply", "kind": "drop", "targets": [1, 2], "params": {},
                    "source": "scenario", "id": 1, "table": "faults"})
    view.start()
    try:
        async def session() -> None:
            async with websockets.connect(view.url, subprotocols=SUBPROTOCOLS, proxy=None, compression=None,
                                          open_timeout=DEADLINE_S) as ws:
                client = Client(ws)
                await client.handshake({"/desired", "/faults", fx.estimate_topic(4)})
                scene_update = protobuf_class(client.channels["/desired"])
                log_message = protobuf_class(client.channels["/faults"])
                # The data stopped changing before anyone subscribed: a subscription is still served.
                await client.subscribe("/desired", "/faults", fx.estimate_topic(4))
                want = {"/desired", "/faults", fx.estimate_topic(4)}
                deadline = time.monotonic() + DEADLINE_S
                while want:
                    topic, log_time, payload = await client.next_message(deadline)
                    want.discard(topic)
                    if topic == "/desired":
                        ids = [e.id for e in scene_update(payload).entities]
                        assert ids == ["centroid-path", "centroid", "formation"]
                        assert log_time == round(sc.time(3) * 1e9)
                    elif topic == "/faults":
                        log = log_message(payload)
                        assert log.message.startswith("link [1, 2]: drop starts")
                        assert log_time == round(sc.time(2) * 1e9)
                    else:
                        spheres = [e.spheres[0].pose.position for e in scene_update(payload).entities]
                        np.testing.assert_allclose([(p.x, p.y) for p in spheres], est[4], rtol=1e-12)
                # Unsubscribing calls the listener too (the SDK logs an error when it cannot).
                await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [1, 2, 3]}))
                wait_until(lambda: not any(ch.has_sinks() for _, ch in view._channels),
                           DEADLINE_S, interval=0.01, what="the unsubscriptions")
                # the estimates were wanted while an estimate channel was shown, and only then
                wait_until(lambda: wants == [True, False],
                           DEADLINE_S, interval=0.01, what="the estimates dropped again")

        with caplog.at_level(logging.ERROR):
            asyncio.run(session())
        assert not [r.getMessage() for r in caplog.records if r.name.startswith("foxglove")]
        assert view.stats["errors"] == 0, view.last_error
    finally:
        view.stop()


def test_without_a_client_nothing_is_built_and_unchanged_ticks_are_dropped(paper: Scenario) -> None:
    cache = Cache()
    x, est = team_step(paper, 0, np.random.default_rng(2), range(1, paper.n_agents + 1))
    put_step(cache, paper, 0, x, est)
    view = LiveView(paper, NS, cache.latest, port=0, rate_hz=100.0)
    view.start()
    try:
        wait_until(lambda: view.stats["dropped"] >= 3, DEADLINE_S, interval=0.01, what="unchanged ticks")
        stats = view.stats
        assert stats["idle"] >= 1  # the first tick saw new data but nobody to send it to
        assert sum(stats["messages"].values()) == 0
        assert stats["errors"] == 0, view.last_error
    finally:
        view.stop()


def _connects(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=2.0):
            return True
    except OSError:
        return False


def test_stop_closes_the_port_and_is_idempotent(paper: Scenario) -> None:
    view = LiveView(paper, NS, Cache().latest, port=0)
    view.stop()  # before start: nothing to do
    view = LiveView(paper, NS, Cache().latest, port=0)
    view.start()
    port = view.port
    assert _connects(port)
    with pytest.raises(RuntimeError, match="started once"):
        view.start()
    view.stop()
    assert not _connects(port)
    view.stop()
    assert view.port == port


def test_a_busy_port_and_bad_arguments_are_refused(paper: Scenario) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        view = LiveView(paper, NS, Cache().latest, port=busy)
        with pytest.raises(RuntimeError, match=f"cannot start the Foxglove server on 127.0.0.1:{busy}"):
            view.start()
        view.stop()
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="rate_hz"):
            LiveView(paper, NS, Cache().latest, rate_hz=bad)
    for bad_port in (-1, 65536, True):
        with pytest.raises(ValueError, match="port"):
            LiveView(paper, NS, Cache().latest, port=bad_port)
    with pytest.raises(ValueError, match="namespace"):
        LiveView(paper, "bad/*", Cache().latest)


def test_estimate_channels_take_turns_beyond_the_budget() -> None:
    n = 30  # 500 // 30 = 16 estimate channels a tick: two ticks for all of them
    edges = ", ".join(f"[{i}, {i % n + 1}]" for i in range(1, n + 1))
    sc = loads(f"""n_agents = {n}
dim = 2
duration = 10.0
dt = 0.05
[gains]
ko = 0.6
k1c = 0.5
k2c = 0.5
[topology]
edges = [{edges}]
[centroid]
kind = "static"
point = [0.0, 0.0]
[formation]
kind = "circle"
radius = 2.0
[initial]
random_box = [[-3.0, -3.0], [3.0, 3.0]]
""")
    assert MAX_ESTIMATE_ENTITIES_PER_TICK // n < n
    cache = Cache()
    x, est = team_step(sc, 0, np.random.default_rng(3), range(1, n + 1))
    view = LiveView(sc, NS, cache.latest, port=0, rate_hz=50.0)
    view.start()
    try:
        topics = {fx.estimate_topic(i): i for i in range(1, n + 1)}

        async def session() -> None:
            async with websockets.connect(view.url, subprotocols=SUBPROTOCOLS, proxy=None, compression=None,
                                          open_timeout=DEADLINE_S) as ws:
                client = Client(ws)
                await client.handshake(set(topics))
                await client.subscribe(*topics)
                scene_update = protobuf_class(client.channels[fx.estimate_topic(1)])
                # Subscribed before the data: only the budget spreads the first sends over ticks.
                wait_until(lambda: all(view._channels[i][1].has_sinks() for i in range(1, n + 1)),
                           DEADLINE_S, interval=0.01, what="subscriptions")
                put_step(cache, sc, 0, x, est)
                left = set(topics)
                deadline = time.monotonic() + DEADLINE_S
                while left:
                    topic, _, payload = await client.next_message(deadline)
                    assert topic in left, f"{topic}: sent twice though its estimate never changed"
                    left.discard(topic)
                    spheres = [e.spheres[0].pose.position for e in scene_update(payload).entities]
                    np.testing.assert_allclose([(p.x, p.y) for p in spheres], est[topics[topic]], rtol=1e-12)

        asyncio.run(session())
        stats = view.stats
        assert stats["deferred"] >= 1
        assert all(stats["messages"][t] == 1 for t in topics)
        assert stats["errors"] == 0, view.last_error
    finally:
        view.stop()
