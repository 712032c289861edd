"""Status rounds: the robots' and the world's status, the panel's status document, and its answers.

Floor 5 (the application), :mod:`formation.runtime`.

The monitor loop never waits on a robot: a panel's status query is parked, a round of the robots' status
(:class:`bus.query.Round`) is started or polled, and the parked queries are answered once the round is done
(or at once from a round fresh enough). The blocking asks (:func:`query_world`, :func:`world_tick`,
:meth:`StatusRounds.query_status`) are for the end of the run and for a lockstep team that holds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from bus import keys, wire
from bus.feed import LatestFeed
from bus.query import Round, ask, decoded
from formation.results import rundir as results
from formation.runtime.bridge import PERMIT_WINDOW
from formation.runtime.children import Children
from formation.runtime.presence import Watch
from formation.runtime.state import RunState

__all__ = ["STATUS_FRESH_S", "STATUS_KEEP_S", "STATUS_QUERY_S", "StatusRounds", "query_world", "reply_data",
           "world_tick"]

#: A panel's status is answered from the robots' answers of at most this long ago [s]; older, the
#: orchestrator asks the robots again (without waiting in its loop) and answers when they have.
STATUS_FRESH_S = 0.3
#: The longest the orchestrator waits for the robots' status answers of one round [s].
STATUS_QUERY_S = 1.0
#: A panel is shown a robot's status answer for at most this long after it came [s]: a robot that stopped
#: answering (killed, restarting) shows no counters rather than those of a process that is gone.
STATUS_KEEP_S = 3.0


def reply_data(answer: zenoh.Sample) -> dict[str, Any] | None:
    """The ``data`` of a well-formed reply (the world's status), else None."""
    msg = decoded(answer, "reply")
    data = msg.get("data") if msg is not None else None
    return data if isinstance(data, dict) else None


def query_world(session: zenoh.Session, ns: str) -> dict[str, Any] | None:
    """The world's counters (missing commands, motor-watchdog stops, rejections), or None if it did not answer."""
    for answer in ask(session, keys.world_status_key(ns), timeout=3.0):
        if (data := reply_data(answer)) is not None:
            return data
    return None


def world_tick(session: zenoh.Session, ns: str) -> int | None:
    """The newest step the world has put (one before the step its status says it is at), if it answers."""
    for answer in ask(session, keys.world_status_key(ns), timeout=0.5):
        if (msg := decoded(answer, "reply")) is None:
            continue
        step = msg.get("step")
        if isinstance(step, int) and not isinstance(step, bool):
            return step - 1
    return None


class StatusRounds:
    """The robots' newest status answers, the round in flight, and the panels' status queries parked.

    ``feed`` gives the run's thin live stream (the truth; estimates a round fetched) once it is open.
    """

    def __init__(self, run: RunState, children: Children, watch: Watch,
                 feed: Callable[[], LatestFeed | None]) -> None:
        self.run, self.children, self.watch, self.feed = run, children, watch, feed
        # The newest answer of each robot, and the round in flight.
        self.robot_status: dict[str, dict[str, Any]] = {}
        self.status_came: dict[str, float] = {}  # monotonic time of each robot's newest answer
        self.status_round: tuple[Round, dict[str, Any]] | None = None
        self.status_at = -math.inf  # monotonic time the newest complete round started
        self.status_waiting: list[zenoh.Query] = []  # status queries answered when a round completes
        self.estimate_round: Round | None = None  # with a status round
        self.status_q: Any = None  # the <ns>/status queryable's ring, once the session is open

    def serve_status(self) -> None:
        while (query := self.status_q.try_recv()) is not None:
            self.status_waiting.append(query)
        if self.status_waiting and (time.monotonic() - self.status_at <= STATUS_FRESH_S
                                    or self.poll_robot_status(estimates=True)):
            self.answer_status()

    def park_all(self) -> None:
        """The end: every status query that came, parked for :meth:`answer_status` (not left to time out)."""
        while (query := self.status_q.try_recv()) is not None:
            self.status_waiting.append(query)

    def answer_status(self) -> None:
        """Answer every parked status query with the status document as it is now."""
        if not self.status_waiting:
            return
        payload = wire.encode_reply(True, step=max(self.run.last_step, 0), data=self.status_doc())
        for query in self.status_waiting:
            try:
                query.reply(keys.orchestrator_status_key(self.run.ns), payload)
            except zenoh.ZError:  # its asker gave up
                pass
            query.drop()
        self.status_waiting.clear()

    def poll_robot_status(self, estimates: bool = False) -> bool:
        """One round of the robots' status, without waiting: start it, or take what has come; True once done.

        ``estimates``: the round also asks for every robot's newest estimate (a panel's live errors); the
        overload watch does not, so an unwatched run sends no estimates to the orchestrator at all."""
        run = self.run
        if self.status_round is None:
            session, depth = run.require_session(), max(64, 2 * run.sc.n_agents)
            self.status_round = (Round(session, keys.status_pattern(run.ns), target=zenoh.QueryTarget.ALL,
                                       timeout=STATUS_QUERY_S, depth=depth), {})
            if estimates:  # the robots' newest estimates for a panel's errors (not streamed: N^2 bytes a step)
                self.estimate_round = Round(session, keys.estimate_pattern(run.ns),
                                            target=zenoh.QueryTarget.ALL, timeout=STATUS_QUERY_S, depth=depth)
        self.take_estimates()
        rnd, got = self.status_round
        for answer in rnd.take():
            got.update(self.status_of(answer))
        if rnd.done:  # every robot answered, or the round timed out
            self.robot_status.update(got)
            self.status_came.update(dict.fromkeys(got, time.monotonic()))
            self.status_round, self.status_at = None, rnd.started
            return True
        return False

    def take_estimates(self) -> None:
        """The estimate answers of the round in flight, into the feed (unless a live view streams them)."""
        rnd, feed = self.estimate_round, self.feed()
        if rnd is None or feed is None:
            return
        for answer in rnd.take():
            if not feed.subscribed(key := str(answer.key_expr)):
                feed.note(key, answer.payload.to_bytes())
        if rnd.done:  # every robot answered, or the round timed out
            self.estimate_round = None

    def query_status(self, session: zenoh.Session, timeout: float = 3.0) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for answer in ask(session, keys.status_pattern(self.run.ns), target=zenoh.QueryTarget.ALL, timeout=timeout):
            out.update(self.status_of(answer))
        return dict(sorted(out.items(), key=lambda kv: int(kv[0])))

    def status_of(self, answer: zenoh.Sample) -> dict[str, Any]:
        """``{"<id>": status}`` of one robot's status answer ({} for a malformed one)."""
        if (msg := decoded(answer, "status", n_agents=self.run.sc.n_agents)) is None:
            return {}
        msg.pop("v"), msg.pop("kind")
        return {str(msg["id"]): msg}

    def salvage_status(self, session: zenoh.Session, run_info: dict[str, Any]) -> None:
        """An interrupted or failed run: ``status.json`` with what the robots still up answer now, and
        for the others the newest answer the orchestrator has (from a panel's status)."""
        try:
            status = {**self.robot_status, **self.query_status(session, timeout=STATUS_QUERY_S)}
            if not status:  # no robot ever answered (it failed before they came up)
                return
            results.write_json(self.run.out / "status.json", dict(sorted(status.items(), key=lambda kv: int(kv[0]))))
            run_info["status"] = status
        except (KeyboardInterrupt, SystemExit, zenoh.ZError, OSError):  # a second Ctrl-C: go on stopping
            pass

    def status_doc(self) -> dict[str, Any]:
        """What ``formation panel status`` shows: per robot, links, faults in force."""
        run = self.run
        sc = run.desk.scenario
        step = max(run.last_step, 0)
        state = sc.schedule.state_at(sc.time(step))
        robots = {}
        now = time.monotonic()  # poll_robot_status keeps it fresh while panels ask
        status = {rid: msg for rid, msg in self.robot_status.items()
                  if now - self.status_came.get(rid, -math.inf) <= STATUS_KEEP_S}
        errors = self.live_errors()
        absent = self.watch.absent()
        for i in range(1, sc.n_agents + 1):
            child = self.children.children.get(f"robot {i}")
            gone = absent.get(f"robot {i}")
            robots[str(i)] = {"down": i in state.down, "process": child.proc.pid if child else None,
                              # its alive token: a process on another host or in a container counts too
                              "alive": self.watch.is_alive(keys.agent_role(i)),
                              "absent_since_step": gone[0] if gone else None,
                              "restarts": self.children.restarts.get(i, 0),
                              "error": None if i in state.down else errors.get(i), **status.get(str(i), {})}
        links = []
        for a, b in sorted({(min(e), max(e)) for _, g in sc.schedule.graphs() for e in g.edges}):
            in_graph = (a, b) in {(min(e), max(e)) for e in state.graph.edges}
            what = "up" if in_graph else "absent"
            if (a, b) in state.dropped:
                what = "dropped"
            elif state.loss_p(a, b) > 0:
                what = f"lossy p={state.loss_p(a, b):g}"
            elif max(state.delay(a, b), state.delay(b, a)):
                what = f"delayed {max(state.delay(a, b), state.delay(b, a))}"
            if a in state.down or b in state.down:
                what += ", robot down"
            links.append({"a": a, "b": b, "state": what})
        if sc.fdi is not None:  # who names whom (each robot's status carries what its detector holds)
            for j in range(1, sc.n_agents + 1):
                robots[str(j)]["isolated_by"] = [i for i in range(1, sc.n_agents + 1)
                                                 if j in (robots[str(i)].get("fdi") or {}).get("isolated", ())]
                robots[str(j)]["excluded"] = any(j in (robots[str(i)].get("fdi") or {}).get("excluded", ())
                                                 for i in range(1, sc.n_agents + 1))
        res = sc.resilience
        if res is not None and res.blocklist:  # who accused and who blocklisted whom (the robots' fdi events)
            for j in range(1, sc.n_agents + 1):
                robots[str(j)]["accused_by"] = sorted(run.accused.get(j, {}))
                robots[str(j)]["blocklisted_by"] = sorted(run.blocklisted.get(j, {}))
        return {"step": step, "n_steps": sc.n_steps, "permit": run.permit, "permit_window": PERMIT_WINDOW,
                "clock": run.opts.clock, "fdi": sc.fdi.action if sc.fdi is not None else None,
                "resilience": {"mode": res.mode, "f": res.f} if res is not None else None,
                "t": sc.time(step), "dt": sc.dt, "dim": sc.dim, "robots": robots, "links": links,
                "faults": [r for r in run.desk.records()], "version": run.desk.version}

    def live_errors(self) -> dict[int, float]:
        """Each robot's newest estimate against the world's newest truth [m]: the truth from the thin live
        stream, the estimates from the live view's subscriptions or else the last status round's query."""
        sc, ns = self.run.sc, self.run.ns
        feed = self.feed()
        if feed is None:
            return {}
        truth = feed.latest(keys.truth_key(ns))
        if truth is None:
            return {}
        try:
            x = wire.truth_arrays(wire.decode(truth, kind="truth", n_agents=sc.n_agents))[0]
        except wire.MessageError:
            return {}
        out = {}
        for i in range(1, sc.n_agents + 1):
            payload = feed.latest(keys.estimate_key(ns, i))
            if payload is None:
                continue
            try:
                est = wire.decode_estimate(payload, sender=i, n_agents=sc.n_agents, dim=sc.dim)
            except wire.MessageError:
                continue
            out[i] = float(np.linalg.norm(est.array - x))
        return out
