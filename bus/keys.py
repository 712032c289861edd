"""Every Zenoh key expression of the runtime, built here and nowhere else.

Floor 3 (the communication contract): pure string functions, no Zenoh session.
Every key lives under a namespace ``ns`` so that several runs can share one
Zenoh network without seeing each other. Robot ids are 1-based, as in the
paper (agents :math:`1, \\dots, N`). ``docs/protocol.md`` lists who publishes
what on each key and the payloads (:mod:`bus.wire`).

=====================================  ======================================
key                                    content
=====================================  ======================================
``<ns>/agent/<i>/estimate``            robot *i*'s observer estimate (and its
                                       queryable: ``?step=k`` replays step k)
``<ns>/agent/<i>/cmd``                 velocity command of robot *i*
``<ns>/agent/<i>/status``              robot *i*'s status queryable
``<ns>/agent/<i>/fdi``                 robot *i*'s fault-detection events
``<ns>/world/pose/<i>``                measured pose of robot *i*
``<ns>/world/proximity/<i>``           robots seen by robot *i*'s range sensor
``<ns>/world/truth``                   true state of every robot (recorder)
``<ns>/world/tick``                    the world's clock
``<ns>/world/status``                  the world's status queryable
``<ns>/schedule``                      the fault tables in force (orchestrator)
``<ns>/faults``                        every applied fault, for the record
``<ns>/control``                       start / stop / permit (orchestrator)
``<ns>/panel``                         the orchestrator's queryable for panels
``<ns>/scenario``                      the orchestrator's queryable serving the
                                       scenario (text, sha256, robot model)
``<ns>/run/*``                         the orchestrator's queryable for
                                       processes joining a running team
``<ns>/record/<role>``                 a process's local record of what it
                                       published (queryable, at the end)
``<ns>/<state>/<role>``                liveliness tokens: state ``alive``,
                                       ``ready`` or ``done``; role
                                       ``agent/<i>``, ``world``,
                                       ``orchestrator``
=====================================  ======================================

Liveliness tokens live under ``<ns>/<state>/...`` rather than next to the data
so that one liveliness subscriber on ``<ns>/alive/**`` sees every process.
"""

from __future__ import annotations

import operator
from functools import lru_cache
from typing import Final

__all__ = [
    "ORCHESTRATOR_ROLE",
    "TOKEN_STATES",
    "WORLD_ROLE",
    "adminspace_pattern",
    "agent_role",
    "all_key",
    "cmd_key",
    "cmd_selector",
    "control_key",
    "estimate_key",
    "estimate_pattern",
    "estimate_selector",
    "faults_key",
    "fdi_key",
    "fdi_pattern",
    "orchestrator_status_key",
    "panel_key",
    "parse_agent_key",
    "parse_truth_key",
    "pose_key",
    "pose_selector",
    "proximity_key",
    "proximity_selector",
    "record_key",
    "record_pattern",
    "role_label",
    "role_order",
    "RUN_ITEMS",
    "run_item_key",
    "run_key",
    "scenario_key",
    "schedule_key",
    "role_of_token",
    "status_key",
    "status_pattern",
    "tick_key",
    "token_key",
    "token_pattern",
    "truth_key",
    "validate_namespace",
    "world_pattern",
    "world_status_key",
]

# Characters with a meaning in Zenoh key expressions or selectors:
# `*` wildcard, `$` sub-chunk wildcard (`$*`), `#` and `?` are reserved /
# start the selector parameters.
_FORBIDDEN_CHARS: Final = ("*", "$", "#", "?")

#: Roles of the runtime's processes in liveliness token keys (robots: :func:`agent_role`).
WORLD_ROLE: Final = "world"
ORCHESTRATOR_ROLE: Final = "orchestrator"
#: The three tokens of the start-up handshake (:mod:`bus.node`): subscribers
#: declared, every peer seen, last step published.
TOKEN_STATES: Final = ("alive", "ready", "done")


@lru_cache(maxsize=64)
def validate_namespace(ns: str) -> str:
    """Check that `ns` can prefix every key of this module.

    Parameters
    ----------
    ns : str
        Namespace, one or more ``/``-separated chunks, e.g. ``"formation"`` or
        ``"lab/run-3"``.

    Returns
    -------
    str
        `ns` unchanged, so the call can be used inline.

    Raises
    ------
    ValueError
        If `ns` is not a string, is empty, contains one of ``* $ # ?``, starts
        or ends with ``/``, contains an empty chunk (``//``), or has a chunk
        starting with ``@`` (a Zenoh *verbatim* chunk, never matched by
        wildcards, and the prefix of the admin space ``@/...``).
    """
    if not isinstance(ns, str):
        raise ValueError(f"namespace must be a str, got {type(ns).__name__}")
    if not ns:
        raise ValueError("namespace is empty")
    for ch in _FORBIDDEN_CHARS:
        if ch in ns:
            raise ValueError(f"namespace {ns!r} contains the reserved character {ch!r}")
    if ns.startswith("/"):
        raise ValueError(f"namespace {ns!r} has a leading '/'")
    if ns.endswith("/"):
        raise ValueError(f"namespace {ns!r} has a trailing '/'")
    if "//" in ns:
        raise ValueError(f"namespace {ns!r} contains an empty chunk '//'")
    if any(chunk.startswith("@") for chunk in ns.split("/")):
        raise ValueError(f"namespace {ns!r} has a chunk starting with '@' (verbatim chunk)")
    return ns


def _robot(i: int) -> int:
    # bool is an int subclass; `True` as robot 1 is always a bug.
    if isinstance(i, bool):
        raise ValueError("robot id must be an int, got bool")
    try:
        i = operator.index(i)  # accepts numpy integers, rejects floats
    except TypeError:
        raise ValueError(f"robot id must be an int, got {type(i).__name__}") from None
    if i < 1:
        raise ValueError(f"robot id must be >= 1 (ids are 1-based), got {i}")
    return i


def _ns(ns: str) -> str:
    return validate_namespace(ns)


# --------------------------------------------------------------------------- robots


def estimate_key(ns: str, i: int) -> str:
    """Robot `i`'s estimate: ``<ns>/agent/<i>/estimate``."""
    return f"{_ns(ns)}/agent/{_robot(i)}/estimate"


def estimate_pattern(ns: str) -> str:
    """Every robot's estimate (key expression of a query for each robot's newest): ``<ns>/agent/*/estimate``."""
    return f"{_ns(ns)}/agent/*/estimate"


def estimate_selector(ns: str, i: int, step: int) -> str:
    """Query for robot `i`'s estimate of `step`: ``<ns>/agent/<i>/estimate?step=<k>``."""
    return f"{estimate_key(ns, i)}?step={operator.index(step)}"


def cmd_key(ns: str, i: int) -> str:
    """Robot `i`'s velocity command: ``<ns>/agent/<i>/cmd``."""
    return f"{_ns(ns)}/agent/{_robot(i)}/cmd"


def cmd_selector(ns: str, i: int, step: int) -> str:
    """Query for robot `i`'s command of `step` (lockstep; its queryable): ``<ns>/agent/<i>/cmd?step=<k>``."""
    return f"{cmd_key(ns, i)}?step={operator.index(step)}"


def status_key(ns: str, i: int) -> str:
    """Robot `i`'s status queryable: ``<ns>/agent/<i>/status``."""
    return f"{_ns(ns)}/agent/{_robot(i)}/status"


def status_pattern(ns: str) -> str:
    """Every robot's status queryable: ``<ns>/agent/*/status``."""
    return f"{_ns(ns)}/agent/*/status"


def fdi_key(ns: str, i: int) -> str:
    """Robot `i`'s fault-detection events (``fdi`` messages): ``<ns>/agent/<i>/fdi``."""
    return f"{_ns(ns)}/agent/{_robot(i)}/fdi"


def fdi_pattern(ns: str) -> str:
    """Every robot's fault-detection events: ``<ns>/agent/*/fdi``."""
    return f"{_ns(ns)}/agent/*/fdi"


# --------------------------------------------------------------------------- world


def pose_key(ns: str, i: int) -> str:
    """Robot `i`'s measured pose: ``<ns>/world/pose/<i>``."""
    return f"{_ns(ns)}/world/pose/{_robot(i)}"


def proximity_key(ns: str, i: int) -> str:
    """Robot `i`'s proximity reading: ``<ns>/world/proximity/<i>``."""
    return f"{_ns(ns)}/world/proximity/{_robot(i)}"


def pose_selector(ns: str, i: int, step: int) -> str:
    """Query for robot `i`'s pose of `step` (the world's queryable): ``<ns>/world/pose/<i>?step=<k>``."""
    return f"{pose_key(ns, i)}?step={operator.index(step)}"


def proximity_selector(ns: str, i: int, step: int) -> str:
    """Query for robot `i`'s proximity reading of `step`: ``<ns>/world/proximity/<i>?step=<k>``."""
    return f"{proximity_key(ns, i)}?step={operator.index(step)}"


def truth_key(ns: str) -> str:
    """The world's true state each step (for the recording): ``<ns>/world/truth``."""
    return f"{_ns(ns)}/world/truth"


def world_pattern(ns: str) -> str:
    """Every key the world publishes or serves: ``<ns>/world/**``."""
    return f"{_ns(ns)}/world/**"


def world_status_key(ns: str) -> str:
    """The world's status queryable (its counters): ``<ns>/world/status``."""
    return f"{_ns(ns)}/world/status"


def tick_key(ns: str) -> str:
    """The world's clock: ``<ns>/world/tick``."""
    return f"{_ns(ns)}/world/tick"


# --------------------------------------------------------------------------- orchestrator


def schedule_key(ns: str) -> str:
    """The fault tables in force, versioned: ``<ns>/schedule``."""
    return f"{_ns(ns)}/schedule"


def faults_key(ns: str) -> str:
    """Every applied fault and its end, for the record: ``<ns>/faults``."""
    return f"{_ns(ns)}/faults"


def scenario_key(ns: str) -> str:
    """The orchestrator's queryable serving the run's scenario (text, hash, robot model): ``<ns>/scenario``."""
    return f"{_ns(ns)}/scenario"


def orchestrator_status_key(ns: str) -> str:
    """The orchestrator's read-only queryable of the run's status document: ``<ns>/status``."""
    return f"{_ns(ns)}/status"


def panel_key(ns: str) -> str:
    """The orchestrator's queryable that takes a panel's requests: ``<ns>/panel``."""
    return f"{_ns(ns)}/panel"


#: What the orchestrator's ``<ns>/run/*`` queryable answers, one reply each.
RUN_ITEMS: Final = ("start", "schedule", "permit")


def run_key(ns: str) -> str:
    """The orchestrator's queryable for joining processes: ``<ns>/run/*``."""
    return f"{_ns(ns)}/run/*"


def run_item_key(ns: str, item: str) -> str:
    """One reply of :func:`run_key`: ``<ns>/run/<item>``, item start, schedule or permit.

    Distinct keys: replies to one query that share a key would be consolidated into one.
    """
    if item not in RUN_ITEMS:
        raise ValueError(f"run item must be one of {RUN_ITEMS}; got {item!r}")
    return f"{_ns(ns)}/run/{item}"


def control_key(ns: str) -> str:
    """Start / stop commands: ``<ns>/control``."""
    return f"{_ns(ns)}/control"


def all_key(ns: str) -> str:
    """Every key of the namespace: ``<ns>/**``."""
    return f"{_ns(ns)}/**"


def record_key(ns: str, role: str) -> str:
    """The queryable serving a process's local record (``bus.records``): ``<ns>/record/<role>``."""
    return f"{_ns(ns)}/record/{role}"


def record_pattern(ns: str) -> str:
    """Every process's record queryable: ``<ns>/record/**``."""
    return f"{_ns(ns)}/record/**"


# --------------------------------------------------------------------------- liveliness


def agent_role(i: int) -> str:
    """Role of robot `i` in token keys: ``agent/<i>``."""
    return f"agent/{_robot(i)}"


def _state(state: str) -> str:
    if state not in TOKEN_STATES:
        raise ValueError(f"token state must be one of {TOKEN_STATES}; got {state!r}")
    return state


def token_key(ns: str, state: str, role: str) -> str:
    """Liveliness token ``<ns>/<state>/<role>``: state alive, ready or done; role e.g. ``agent/3``."""
    return f"{_ns(ns)}/{_state(state)}/{role}"


def token_pattern(ns: str, state: str) -> str:
    """Every token of one state: ``<ns>/<state>/**``."""
    return f"{_ns(ns)}/{_state(state)}/**"


def role_of_token(ns: str, key: str) -> str:
    """The role of a token key built by :func:`token_key` (``"agent/3"``, ``"world"``, ...).

    Raises
    ------
    ValueError
        If `key` is not a token of namespace `ns`.
    """
    prefix = _ns(ns) + "/"
    if not key.startswith(prefix):
        raise ValueError(f"key {key!r} is not in namespace {ns!r}")
    state, _, role = key[len(prefix):].partition("/")
    if state not in TOKEN_STATES or not role:
        raise ValueError(f"key {key!r} is not a liveliness token key")
    return role


def role_order(role: str) -> tuple[int, int, str]:
    """Sort key of roles: the world, the orchestrator, then the robots by id."""
    kind, _, rest = role.partition("/")
    if kind == "agent" and rest.isdigit():
        return (2, int(rest), "")
    return (0 if role == WORLD_ROLE else 1 if role == ORCHESTRATOR_ROLE else 3, 0, role)


def role_label(role: str) -> str:
    """How a role is named to users: ``"agent/3"`` -> ``"robot 3"``; others unchanged."""
    kind, _, rest = role.partition("/")
    return f"robot {rest}" if kind == "agent" and rest else role


# --------------------------------------------------------------------------- admin space


def adminspace_pattern(zid: str) -> str:
    """A session's own admin space (needs ``adminspace/enabled``): ``@/<zid>/*``."""
    return f"@/{zid}/*"


# --------------------------------------------------------------------------- parsing


def _parse_id(text: str, key: str) -> int:
    # Only the canonical form the builders produce ("7", never "07", "+7", " 7").
    if not (text.isascii() and text.isdigit()) or text.startswith("0"):
        raise ValueError(f"key {key!r}: {text!r} is not a robot id")
    return int(text)


def parse_agent_key(key: str) -> tuple[str, int, str]:
    """Split a per-robot key into ``(ns, i, kind)``.

    Accepts every key built by :func:`estimate_key`, :func:`cmd_key`,
    :func:`status_key`, :func:`fdi_key` (kind ``"estimate"``, ``"cmd"``, ``"status"``, ``"fdi"``), a
    robot's alive token :func:`token_key` ``(ns, "alive", agent_role(i))``
    (kind ``"alive"``), :func:`pose_key` and :func:`proximity_key` (kind
    ``"pose"``, ``"proximity"``). The key is read
    from the right, so a namespace with several chunks is fine.

    Parameters
    ----------
    key : str
        A concrete key (no wildcards), e.g. ``str(sample.key_expr)``.

    Returns
    -------
    tuple of (str, int, str)
        Namespace, 1-based robot id, kind.

    Raises
    ------
    ValueError
        If `key` is not one of the per-robot keys above, or its namespace or id
        is invalid.

    Examples
    --------
    >>> parse_agent_key("lab/run1/agent/3/estimate")
    ('lab/run1', 3, 'estimate')
    >>> parse_agent_key("formation/alive/agent/12")
    ('formation', 12, 'alive')
    """
    if not isinstance(key, str):
        raise ValueError(f"key must be a str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) >= 4 and parts[-3] == "agent" and parts[-1] in ("estimate", "cmd", "status", "fdi"):
        ns_parts, id_text, kind = parts[:-3], parts[-2], parts[-1]
    elif len(parts) >= 4 and parts[-3] == "alive" and parts[-2] == "agent":
        ns_parts, id_text, kind = parts[:-3], parts[-1], "alive"
    elif len(parts) >= 4 and parts[-3] == "world" and parts[-2] in ("pose", "proximity"):
        ns_parts, id_text, kind = parts[:-3], parts[-1], parts[-2]
    else:
        raise ValueError(f"key {key!r} is not a per-robot key")
    ns = "/".join(ns_parts)
    try:
        validate_namespace(ns)
    except ValueError as exc:
        raise ValueError(f"key {key!r}: {exc}") from None
    return ns, _parse_id(id_text, key), kind


def parse_truth_key(key: str) -> str:
    """The namespace of a :func:`truth_key`.

    Raises
    ------
    ValueError
        If `key` is not ``<ns>/world/truth`` with a valid namespace.

    Examples
    --------
    >>> parse_truth_key("lab/run1/world/truth")
    'lab/run1'
    """
    if not isinstance(key, str):
        raise ValueError(f"key must be a str, got {type(key).__name__}")
    tail = "/world/truth"
    if not key.endswith(tail):
        raise ValueError(f"key {key!r} is not a world truth key")
    ns = key[: -len(tail)]
    try:
        validate_namespace(ns)
    except ValueError as exc:
        raise ValueError(f"key {key!r}: {exc}") from None
    return ns
