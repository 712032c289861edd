"""Writing a scenario document as TOML text (floor 2): :func:`dumps`, floats exactly (``repr``), so that what it
writes parses back to the same scenario.

It may import the standard library and numpy.
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np


def _toml_value(value: Any) -> str:
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not np.isfinite(value):
            raise ValueError(f"TOML value {value!r} is not finite")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} as a TOML value")


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def dumps(doc: dict[str, Any], _prefix: str = "") -> str:
    """A document of tables, arrays of tables and plain values as TOML text (floats exactly: ``repr``)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items()
             if not isinstance(v, dict) and not _is_table_array(v)]
    for k, v in doc.items():
        name = f"{_prefix}{k}"
        if isinstance(v, dict):
            lines += ["", f"[{name}]", dumps(v, name + ".").rstrip("\n")]
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{name}]]", dumps(item, name + ".").rstrip("\n")]
    return "\n".join(lines) + "\n"
