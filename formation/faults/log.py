"""``DIR/faults.jsonl`` read back: the time of a record, and every record of the file.

Floor 5 (the application), lowest rank of ``formation/``; pure but for
reading the file. The orchestrator writes one JSON object a line
(:meth:`formation.faults.desk.Event.record`); the Foxglove export reads the
file, the live view single records as they come.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from experiment.scenario import Scenario

__all__ = ["FaultLogError", "read_faults_jsonl", "record_time"]


class FaultLogError(ValueError):
    """A line of ``faults.jsonl`` is not a fault record."""


def record_time(rec: dict[str, Any], scenario: Scenario) -> float:
    """A record's run time [s]: that of its ``step`` when it has one (an int), else its ``t``.

    Raises
    ------
    ValueError, KeyError, TypeError
        If the record has neither, or its time is not finite or negative.
    """
    step = rec.get("step")
    t = scenario.time(step) if isinstance(step, int) and not isinstance(step, bool) else float(rec["t"])
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"bad time {t!r}")
    return t


def read_faults_jsonl(path: Path, scenario: Scenario) -> list[tuple[float, dict[str, Any], int]]:
    """``(t, record, line)`` of every line of ``faults.jsonl`` (1-based line numbers), in file order.

    Blank lines are skipped, and a cut last line (the writer killed inside it).

    Raises
    ------
    FaultLogError
        ``PATH:LINE: not a fault record: ...`` for any other line that is not
        a JSON object with a valid time (:func:`record_time`).
    """
    text = path.read_text()
    lines = text.splitlines()
    out = []
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError("not a JSON object")
            t = record_time(rec, scenario)
        except (ValueError, KeyError, TypeError) as exc:
            if lineno == len(lines) and not text.endswith("\n"):
                break  # the writer was killed inside its last line
            raise FaultLogError(f"{path}:{lineno}: not a fault record: {exc}") from exc
        out.append((t, rec, lineno))
    return out
