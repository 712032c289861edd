"""Zenoh key expressions used by every process, built in one place.

Every key lives under a namespace ``ns`` so that several runs can share one
Zenoh network without seeing each other. Robot ids are 1-based, as in the
paper (agents :math:`1, \\dots, N`).

=====================================  ======================================
key                                    content (see :mod:`topology.wire`)
=====================================  ======================================
``<ns>/agent/<i>/estimate``            robot *i*'s observer estimate
``<ns>/agent/<i>/cmd``                 velocity command applied by robot *i*
``<ns>/agent/<i>/status``              robot *i*'s status queryable
``<ns>/alive/agent/<i>``               liveliness token of robot *i*
``<ns>/alive/world``                   liveliness token of the world
``<ns>/world/pose/<i>``                measured pose of robot *i*
``<ns>/world/proximity/<i>``           neighbours seen by robot *i*'s sensor
``<ns>/world/tick``                    lockstep clock of the world
``<ns>/topology``                      communication graph in force
``<ns>/control``                       start / stop commands
=====================================  ======================================

Liveliness tokens live under ``<ns>/alive/...`` rather than next to the data
so that one liveliness subscriber on ``<ns>/alive/**`` sees every process.
"""

from __future__ import annotations

import operator
from functools import lru_cache
from typing import Final

__all__ = [
    "AGENT_KINDS",
    "agent_alive_pattern",
    "alive_key",
    "all_key",
    "cmd_key",
    "control_key",
    "estimate_key",
    "parse_agent_key",
    "pose_key",
    "proximity_key",
    "status_key",
    "tick_key",
    "topology_key",
    "validate_namespace",
    "world_alive_key",
]

#: Kinds returned by :func:`parse_agent_key`.
AGENT_KINDS: Final = frozenset({"estimate", "cmd", "status", "alive", "pose", "proximity"})

# Characters with a meaning in Zenoh key expressions or selectors:
# `*` wildcard, `$` sub-chunk wildcard (`$*`), `#` and `?` are reserved /
# start the selector parameters.
_FORBIDDEN_CHARS: Final = ("*", "$", "#", "?")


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


def estimate_key(ns: str, i: int) -> str:
    """Key of robot `i`'s estimate: ``<ns>/agent/<i>/estimate``."""
    return f"{validate_namespace(ns)}/agent/{_robot(i)}/estimate"


def cmd_key(ns: str, i: int) -> str:
    """Key of robot `i`'s applied command: ``<ns>/agent/<i>/cmd``."""
    return f"{validate_namespace(ns)}/agent/{_robot(i)}/cmd"


def status_key(ns: str, i: int) -> str:
    """Key of robot `i`'s status queryable: ``<ns>/agent/<i>/status``."""
    return f"{validate_namespace(ns)}/agent/{_robot(i)}/status"


#: Roles of the runtime's processes in liveliness token keys.
WORLD_ROLE = "world"
ORCHESTRATOR_ROLE = "orchestrator"
#: The three tokens of the start-up handshake (``formation.runtime``).
TOKEN_STATES = ("alive", "ready", "done")


def agent_role(i: int) -> str:
    """Role of robot `i` in token keys: ``agent/<i>``."""
    return f"agent/{_robot(i)}"


def token_key(ns: str, state: str, role: str) -> str:
    """Liveliness token ``<ns>/<state>/<role>``: state alive, ready or done; role e.g. ``agent/3``."""
    if state not in TOKEN_STATES:
        raise ValueError(f"token state must be one of {TOKEN_STATES}; got {state!r}")
    return f"{validate_namespace(ns)}/{state}/{role}"


def alive_key(ns: str, i: int) -> str:
    """Key of robot `i`'s liveliness token: ``<ns>/alive/agent/<i>``."""
    return token_key(ns, "alive", agent_role(i))


def agent_alive_pattern(ns: str) -> str:
    """Pattern matching every robot's liveliness token: ``<ns>/alive/agent/*``."""
    return f"{validate_namespace(ns)}/alive/agent/*"


def world_alive_key(ns: str) -> str:
    """Key of the world's liveliness token: ``<ns>/alive/world``."""
    return token_key(ns, "alive", WORLD_ROLE)


def pose_key(ns: str, i: int) -> str:
    """Key of robot `i`'s measured pose: ``<ns>/world/pose/<i>``."""
    return f"{validate_namespace(ns)}/world/pose/{_robot(i)}"


def proximity_key(ns: str, i: int) -> str:
    """Key of robot `i`'s proximity reading: ``<ns>/world/proximity/<i>``."""
    return f"{validate_namespace(ns)}/world/proximity/{_robot(i)}"


def tick_key(ns: str) -> str:
    """Key of the world clock: ``<ns>/world/tick``."""
    return f"{validate_namespace(ns)}/world/tick"


def topology_key(ns: str) -> str:
    """Key of the graph in force: ``<ns>/topology``."""
    return f"{validate_namespace(ns)}/topology"


def control_key(ns: str) -> str:
    """Key of start/stop commands: ``<ns>/control``."""
    return f"{validate_namespace(ns)}/control"


def all_key(ns: str) -> str:
    """Pattern matching every key of the namespace: ``<ns>/**``."""
    return f"{validate_namespace(ns)}/**"


def _parse_id(text: str, key: str) -> int:
    # Only the canonical form the builders produce ("7", never "07", "+7", " 7").
    if not (text.isascii() and text.isdigit()) or text.startswith("0"):
        raise ValueError(f"key {key!r}: {text!r} is not a robot id")
    return int(text)


def parse_agent_key(key: str) -> tuple[str, int, str]:
    """Split a per-robot key into ``(ns, i, kind)``.

    Accepts every key built by :func:`estimate_key`, :func:`cmd_key`,
    :func:`status_key` (kind ``"estimate"``, ``"cmd"``, ``"status"``),
    :func:`alive_key` (kind ``"alive"``), :func:`pose_key` and
    :func:`proximity_key` (kind ``"pose"``, ``"proximity"``). The key is read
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
    if len(parts) >= 4 and parts[-3] == "agent" and parts[-1] in ("estimate", "cmd", "status"):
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


def truth_key(ns: str) -> str:
    """``<ns>/world/truth``: the world's true state each step (for the recording)."""
    return f"{ns}/world/truth"
