"""Who is there: the processes' alive and done tokens, and what the orchestrator says of those it lost sight of.

Floor 5 (the application), :mod:`formation.runtime`.

A lost process is named with the step it went at (``no sign of robot 3 since step 120``), on the terminal,
in the stall message that fails a run, and in ``degraded`` when the run ends at its last step without it.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any

from bus import keys
from bus.liveliness import Presence, TokenWatch
from formation.runtime.state import RunState

__all__ = ["Watch", "role_names"]


def role_names(ns: str, token_keys: Iterable[str]) -> str:
    """``"world, robot 2, robot 10"`` for a set of token keys of namespace ``ns``."""
    roles = sorted((keys.role_of_token(ns, k) for k in token_keys), key=keys.role_order)
    return ", ".join(keys.role_label(r) for r in roles)


class Watch:
    """The world's and the robots' presence, once the session is open (:meth:`open`)."""

    def __init__(self, run: RunState) -> None:
        self.run = run
        self.alive_watch: TokenWatch | None = None  # the world's and robots' alive tokens
        self.presence: Presence | None = None  # which of them the orchestrator has lost sight of, since when
        self._done_keys: tuple[int, set[str]] | None = None  # want_done: (schedule version, keys)

    def roles(self) -> list[str]:
        return [keys.WORLD_ROLE, *(keys.agent_role(i) for i in range(1, self.run.sc.n_agents + 1))]

    def open(self, alive: TokenWatch) -> None:
        self.alive_watch = alive
        self.presence = Presence(alive, {keys.token_key(self.run.ns, "alive", r): keys.role_label(r)
                                         for r in self.roles()})

    def absent(self) -> dict[str, tuple[int, float]]:
        return self.presence.absent() if self.presence is not None else {}

    def is_alive(self, role: str) -> bool:
        """Whether ``role``'s alive token is there: a process on another host or in a container counts too."""
        return self.alive_watch is not None and keys.token_key(self.run.ns, "alive", role) in self.alive_watch

    def report(self) -> None:
        """Say whom the orchestrator lost sight of (their alive token went) and who is back."""
        if self.presence is None:
            return
        k = max(self.run.last_step, 0)
        gone, back = self.presence.update(k)
        if gone:
            print(f"orchestrator: no sign of {', '.join(gone)} since step {k} (t = {self.run.sc.time(k):g} s)",
                  file=sys.stderr, flush=True)
        for label, went, away in back:
            print(f"orchestrator: {label} back at step {k} after {away:.1f} s (gone since step {went})"
                  f"{self._rejoin_text(label, k)}", file=sys.stderr, flush=True)

    def _rejoin_text(self, label: str, k: int) -> str:
        """For a restarted robot whose process came back before the schedule lets it rejoin (a crash window's
        restart is spawned early, to be ready at its step): when it rejoins. Empty otherwise."""
        sc, desk = self.run.sc, self.run.desk
        robot = next((i for i in range(1, sc.n_agents + 1) if keys.role_label(keys.agent_role(i)) == label), None)
        if robot is None or robot not in desk.down_at(k):
            return ""
        rejoin = next((s for s in range(k + 1, sc.n_steps + 1) if robot not in desk.down_at(s)), None)
        if rejoin is None:
            return "; its process is up, but the schedule keeps it down to the end"
        return (f"; its process is up, and it rejoins the team at step {rejoin} (t = {sc.time(rejoin):g} s), "
                "as scheduled")

    def absent_text(self) -> str:
        """Whom the orchestrator has no sign of now, and since when, for a log line."""
        absent = self.absent()
        if not absent:
            return "every process is there (some may be cut off from each other)"
        return "no sign of " + ", ".join(f"{label} since step {step} ({away:.0f} s)"
                                         for label, (step, away) in absent.items())

    def stall_message(self, quiet: float, limit: float) -> str:
        absent = self.absent()
        last_step = self.run.last_step
        where = f"see the logs in {self.run.out / 'logs'}"
        if keys.role_label(keys.WORLD_ROLE) in absent:
            step, away = absent[keys.role_label(keys.WORLD_ROLE)]
            return (f"the world is gone: no tick since step {last_step}, no sign of the world since step "
                    f"{step} ({away:.0f} s; the orphan timeout is {limit:.0f} s); {where}")
        return (f"the run stalled at step {last_step}: no tick for {quiet:.0f} s (the orphan timeout) "
                f"although the world is there; {self.absent_text()}; {where}")

    def degraded(self, missing: set[str]) -> list[dict[str, Any]]:
        """The run reached its last step without some robots' done tokens: name them and since when."""
        absent = self.absent()
        sc = self.run.sc
        out = []
        for role in sorted((keys.role_of_token(self.run.ns, k) for k in missing), key=keys.role_order):
            label = keys.role_label(role)
            if label in absent:
                step, away = absent[label]
                out.append({"process": label, "since_step": step, "since_t": sc.time(step),
                            "reason": f"no sign of it since step {step} (t = {sc.time(step):g} s)"})
            else:
                out.append({"process": label, "since_step": None, "since_t": None,
                            "reason": "there, but not done by the end"})
        print(f"orchestrator: the run reached its last step (step {sc.n_steps}) without "
              + "; ".join(f"{d['process']} ({d['reason']})" for d in out)
              + ": it completes degraded, with what was recorded", file=sys.stderr, flush=True)
        return out

    def want_done(self) -> set[str]:
        """Done tokens to wait for: the world and every robot up at the last step (built once per schedule
        version: the monitor asks at every poll)."""
        desk, ns, sc = self.run.desk, self.run.ns, self.run.sc
        cached = self._done_keys
        if cached is not None and cached[0] == desk.version:
            return cached[1]
        down = desk.down_at(sc.n_steps)
        want = {keys.token_key(ns, "done", keys.WORLD_ROLE)} | {
            keys.token_key(ns, "done", keys.agent_role(i)) for i in range(1, sc.n_agents + 1)
            if i not in down}
        self._done_keys = (desk.version, want)
        return want

    def remote_roles(self) -> list[str]:
        """Roles whose processes ran elsewhere (--spawn none, containers) and keep their records there: those
        whose alive token was seen (one that never came has no record), once the run started (a process opens
        its record at the start)."""
        if self.run.opts.spawn == "local" or self.alive_watch is None or self.run.t0 is None:
            return []
        watch = self.alive_watch
        seen = watch.alive | set(watch.left)
        return [r for r in self.roles() if keys.token_key(self.run.ns, "alive", r) in seen]
