"""Faults in words: the one place a fault becomes a sentence (the panel's faults pane, Foxglove's ``/faults``).

Floor 5 (the application), lowest rank of ``formation/``; pure strings from
plain data (a desk entry, a ``faults.jsonl`` record, a schedule window's
fields), so that the rooms above (the panel, the Foxglove export and live
view) say a fault the same way. The sentences of an FDI event live lower, in
:mod:`agents.fdi`, because the robot process prints them too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["describe_fault", "record_text", "switch_text", "window_text"]


def describe_fault(table: str, entry: dict[str, Any]) -> str:
    """A desk entry on one line: ``drop 1-2 from 4.95 s``, ``crash 3 17-24.35 s``, ``loss 2-3 p=0.4 60-70 s``."""
    if "link" in entry:
        extra = (f" p={entry['p']:g}" if "p" in entry else f" {entry['steps']} steps" if "steps" in entry
                 else f" up to {entry['max_ms']:g} ms" if "max_ms" in entry
                 else f" g2b={entry['p_good_to_bad']:g} b2g={entry['p_bad_to_good']:g}" if "p_good_to_bad" in entry
                 else "")
        what = f"{entry['kind']} {entry['link'][0]}-{entry['link'][1]}{extra}"
    elif table == "crashes":
        what = f"crash {entry['agent']}"
    else:  # a robot's fault by kind alone: its vector is in `status --json` (the pane stays narrow)
        what = f"{entry['kind']} {entry['agent']}"
    start = entry.get("start", entry.get("at"))
    end = entry.get("end", entry.get("restart"))
    return f"{what} {start:.4g}-{end:.4g} s" if end is not None else f"{what} from {start:.4g} s"


def record_text(rec: dict[str, Any]) -> str:
    """A ``faults.jsonl`` record (:class:`formation.faults.desk.Event`) as one sentence."""
    table, event, kind = rec.get("table"), rec.get("event"), rec.get("kind")
    targets, params = rec.get("targets") or [], rec.get("params") or {}
    extra = "".join(f" {k}={v}" for k, v in params.items() if not (table == "crashes" and k == "warm"))
    if table == "faults":
        what = f"link {list(targets)}: {kind}{extra} {'starts' if event == 'apply' else 'ends'}"
    elif table == "crashes":
        robot = targets[0] if targets else "?"
        if event == "apply":
            what = f"robot {robot}: crash"
        else:
            what = f"robot {robot}: restart ({'warm' if params.get('warm', True) else 'cold'})"
    elif table == "actuator_faults":
        robot = targets[0] if targets else "?"
        what = f"robot {robot}: actuator {kind}{extra} {'starts' if event == 'apply' else 'ends'}"
    elif table == "robot_faults":
        robot = targets[0] if targets else "?"
        what = f"robot {robot}: {kind}{extra} {'starts' if event == 'apply' else 'ends'}"
    elif table == "network":
        done = "applied" if event == "apply" else "ended"
        what = f"network: {kind} {list(targets)}{extra} ({done} in the containers)"
    else:
        what = f"{event} {kind} {targets}{extra}"
    where = [f"source {rec['source']}" if "source" in rec else None,
             f"fault #{rec['id']}" if "id" in rec else None,
             f"step {rec['step']}" if "step" in rec else None]
    return what + " (" + ", ".join(w for w in where if w) + ")"


def switch_text(edges: Sequence[Sequence[int]]) -> str:
    """A topology switch to the graph of ``edges``: ``topology switch: [[1, 2], ...]`` (a count beyond 12 links)."""
    shown = [list(e) for e in edges]
    return f"topology switch: {shown if len(shown) <= 12 else f'{len(shown)} links'}"


def window_text(table: str, kind: str, targets: Sequence[int], params: Mapping[str, Any],
                starts: bool) -> str:
    """The start (``starts``) or end of a scenario's fault window as one sentence.

    The fields are a :class:`formation.results.recovery.FaultWindow`'s:
    ``link [1, 2]: loss p=0.3 starts``, ``robot 3: actuator stuck ends``,
    ``robot 3: crash`` / ``robot 3: restart (cold)``, ``robot 2: sensor_bias [0.05, 0.0] starts``.
    """
    edge = "starts" if starts else "ends"
    if table == "faults":
        extra = (f" p={params['p']:g}" if kind == "loss" else f" steps={params['steps']}" if kind == "delay"
                 else "")
        return f"link {list(targets)}: {kind}{extra} {edge}"
    robot = targets[0]
    if table == "actuator_faults":
        bias = f" bias={params['bias']}" if kind == "bias" else ""
        return f"robot {robot}: actuator {kind}{bias} {edge}"
    if table == "crashes":
        return f"robot {robot}: crash" if starts else f"robot {robot}: restart ({'warm' if params['warm'] else 'cold'})"
    what = f" std={params['std']:g}" if kind == "noise_burst" else f" {params['vector']}"
    return f"robot {robot}: {kind}{what} {edge}"
