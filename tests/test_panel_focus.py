"""The live panel's command line (issue 29, item 1): typing a command never fires a robot's hotkey.

Driven headless in textual's pilot against the transport fake of ``test_panel_tui``:
the command line has the focus at start, every command the README and the docs
give for the panel is typed there as written, and exactly that fault is requested.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from test_panel_tui import FakeClient, log_text, run, until
from textual.widgets import DataTable, Input

from formation.panel.tui import PanelApp, parse_command

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]

#: What a user types and the one request it means: the README's examples ("Injecting faults", "Detecting
#: faults", the docker backend) and the issue's own (``drop 2 3``), written out so that a rewritten README
#: cannot shrink the test.
TYPED = [
    ("kill 3", ("kill", {"robot": 3})),
    ("drop 2 3", ("drop", {"a": 2, "b": 3})),
    ("drop 1 2", ("drop", {"a": 1, "b": 2})),
    ("partition 1,2 3,4,5", ("partition", {"groups": [[1, 2], [3, 4, 5]]})),
    ("heal", ("heal", {})),
    ("restart 3", ("restart", {"robot": 3, "cold": False})),
    ("restart 3 --cold", ("restart", {"robot": 3, "cold": True})),
    ("kill 9", ("kill", {"robot": 9})),
    ("stuck 3", ("stuck", {"robot": 3})),
    ("isolate 3", ("isolate", {"robot": 3})),
    ("drop 1 2 --for 5", ("drop", {"a": 1, "b": 2, "for": 5.0})),
    ("release 3", ("release", {"robot": 3})),
    ("bias 1 -0.1 0.2", ("bias", {"robot": 1, "bias": [-0.1, 0.2]})),
]

#: The panel's own options, which take a value and are not part of the command typed in the live panel.
_OPTIONS = re.compile(r"--(?:run|backend|project|connect|secure|timeout|identity|namespace)[ =]\S+\s*")


def documented_commands() -> list[str]:
    """Every ``formation panel COMMAND ...`` in README.md and docs/ that the live panel takes as typed."""
    found: list[str] = []
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        if not path.is_file():
            continue
        for match in re.finditer(r"formation panel ([^`\n&#|]+)", path.read_text()):
            text = _OPTIONS.sub("", match.group(1)).strip().rstrip(").,;:")
            try:
                parse_command(text)
            except ValueError:  # status, wait-step, chaos, a syntax line (drop A B): not a fault typed here
                continue
            if text not in found:
                found.append(text)
    return found


def test_the_readme_has_commands_to_type() -> None:
    shown = documented_commands()
    assert {"drop 1 2", "kill 3", "heal"} <= set(shown), shown


def test_the_command_line_has_the_focus_and_each_typed_command_is_that_request_only() -> None:
    typed = TYPED + [(text, parse_command(text)[:2]) for text in documented_commands()
                     if text not in dict(TYPED)]
    client = FakeClient(n=9)

    async def scenario(app: PanelApp, pilot: Any) -> None:
        await until(pilot, lambda: app.doc is not None, "a status")
        assert isinstance(app.focused, Input) and app.focused.id == "command", app.focused
        await until(pilot, lambda: "connected" in " ".join(log_text(app)), "the hint line")
        hint = " ".join(log_text(app))
        assert "Escape" in hint and "robot table" in hint, hint  # how to get to the hotkeys
        for text, want in typed:
            before = len(client.requests)
            await pilot.press(*text, "enter")
            await until(pilot, lambda b=before: len(client.requests) > b, f"the request of {text!r}")
            await pilot.pause(0.1)  # a stray hotkey's request would land by now
            assert client.requests[before:] == [want], (text, client.requests[before:])
            assert app.query_one("#command", Input).value == ""
        assert isinstance(app.focused, Input)  # typing never left the command line
        await pilot.press("escape")  # to the table, where the keys act on the selected robot
        assert isinstance(app.focused, DataTable)
        before = len(client.requests)
        await pilot.press("k")
        await until(pilot, lambda: len(client.requests) > before, "the kill key's request")
        assert client.requests[before:] == [("kill", {"robot": 1})]
        await pilot.press("colon")  # back to the command line
        assert isinstance(app.focused, Input)

    run(scenario, client)


def test_a_look_at_the_panel_as_it_opens(tmp_path: Path) -> None:
    """The screenshot a user sees first (kept in tmp_path: panel-start.svg)."""
    client = FakeClient()

    async def scenario(app: PanelApp, pilot: Any) -> None:
        await until(pilot, lambda: app.doc is not None, "a status")
        await pilot.press(*"kill 3")
        await pilot.pause(0.2)
        app.save_screenshot("panel-start.svg", str(tmp_path))
        shot = (tmp_path / "panel-start.svg").read_text()
        assert "kill" in shot and client.requests == []  # typed, not sent, and no hotkey fired

    run(scenario, client, size=(100, 30))
