"""The live panel (textual) against a fake orchestrator: responsive, honest about pending and ended, fits 80x24.

A transport fake (``FakeClient``, the shape of :class:`formation.panel.client.PanelClient`)
stands in for the run, so that these tests can hold a status query or a
request as long as they like and see what the panel does meanwhile. The
panel against a real run is in ``test_panel.py``.
"""

from __future__ import annotations

import asyncio
import html
import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from rich.text import Text
from textual.widgets import DataTable, Input, RichLog, Static

from formation.panel.client import PanelError, RunEnd
from formation.panel.tui import COLUMNS, PanelApp

pytestmark = pytest.mark.timeout(60)


def status_doc(step: int = 566, n: int = 5) -> dict[str, Any]:
    """A status document as the orchestrator writes it: robot 3 down, a dropped link, faults in every phase."""
    robots = {str(i): {"down": i == 3, "process": 100 + i, "alive": i != 3, "restarts": 0, "id": i,
                       "error": None if i == 3 else 0.62 / i, "neighbours": [(i - 2) % n + 1, i % n + 1],
                       "subscriptions": [], "last_step": step,
                       "counters": {"received": 7270 * i, "stale": 2, "missing": 0, "lost": 0, "deadline_missed": 0,
                                    "queried": 0, "down": 100,
                                    "rejected": {"pose_step_ahead": 30, "field": 1} if i == 2 else {}},
                       "latency_us": {"p50": 350.0, "p99": 1220.0}} for i in range(1, n + 1)}
    links = [{"a": 1, "b": 2, "state": "dropped"}, {"a": 2, "b": 3, "state": "up, robot down"},
             {"a": 3, "b": 4, "state": "delayed 3, robot down"}, {"a": 4, "b": 5, "state": "lossy p=0.4"},
             {"a": 1, "b": 5, "state": "up"}]
    faults = [
        {"id": 0, "table": "faults", "entry": {"link": [1, 2], "kind": "drop", "start": 4.95}, "source": "panel"},
        {"id": 1, "table": "crashes", "entry": {"agent": 3, "at": 17.0, "restart": 24.35, "warm": True},
         "source": "chaos"},  # the issue's: ended, must not be listed as in force
        {"id": 2, "table": "crashes", "entry": {"agent": 3, "at": 26.0}, "source": "panel"},
        {"id": 3, "table": "faults", "entry": {"link": [4, 5], "kind": "loss", "p": 0.4, "start": 20.0, "end": 40.0},
         "source": "script"},
        {"id": 4, "table": "actuator_faults", "entry": {"agent": 1, "kind": "bias", "bias": [0.05, 0.0],
                                                        "start": 60.0, "end": 65.0}, "source": "script"}]
    for i, r in robots.items():  # fault detection (the paper's scenario reports it): 2 and 4 named robot 5
        r["isolated_by"] = [2, 4] if i == "5" else []
        r["excluded"] = False
    return {"step": step, "n_steps": 1200, "permit": -1, "permit_window": 50, "clock": "real", "t": step * 0.05,
            "dt": 0.05, "dim": 2, "robots": robots, "links": links, "faults": faults, "version": 7, "fdi": "exclude"}


class FakeClient:
    """What the panel uses of a PanelClient; status and requests can be held (``hold_*``) or made to fail."""

    def __init__(self, n: int = 5, run_dir: Path | None = None) -> None:
        self.ns, self.timeout, self.identity, self.run_dir, self.n = "formation", 10.0, "panel", run_dir, n
        self.status_gate, self.request_gate = threading.Event(), threading.Event()
        self.status_gate.set()
        self.request_gate.set()
        self.lock = threading.Lock()
        self.in_flight = self.max_in_flight = self.status_calls = 0
        self.requests: list[tuple[str, dict[str, Any]]] = []
        self.end: RunEnd | None = None
        self.silent = False

    def watch_run(self) -> None:
        pass

    def run_end(self) -> RunEnd | None:
        return self.end

    def status(self, timeout: float | None = None) -> dict[str, Any]:
        with self.lock:
            self.in_flight += 1
            self.status_calls += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
        try:
            self.status_gate.wait(10.0)
            if self.silent:
                raise PanelError("no answer from the orchestrator on formation/status within 3 s "
                                 "(is the run still going?)")
            return status_doc(n=self.n)
        finally:
            with self.lock:
                self.in_flight -= 1

    def request(self, op: str, **args: Any) -> dict[str, Any]:
        self.request_gate.wait(10.0)
        self.requests.append((op, args))
        return {"ok": True, "step": 568, "data": {"events": [{}]}}

    def close(self) -> None:
        pass


async def until(pilot: Any, condition: Any, what: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"the panel never showed {what}")
        await pilot.pause(0.05)


def log_text(app: PanelApp) -> list[str]:
    return [line.text for line in app.query_one("#log", RichLog).lines]


def run(scenario: Any, client: FakeClient, size: tuple[int, int] = (130, 36), refresh_s: float = 0.05) -> Any:
    async def main() -> Any:
        app = PanelApp(client, refresh_s=refresh_s)
        async with app.run_test(size=size) as pilot:
            result = await scenario(app, pilot)
        app.stop_threads()
        return result
    return asyncio.run(main())


def test_one_status_query_in_flight_and_every_request_shown_pending_until_answered() -> None:
    client = FakeClient()

    async def scenario(app: PanelApp, pilot: Any) -> None:
        await until(pilot, lambda: app.doc is not None, "a status")
        client.status_gate.clear()  # the orchestrator goes slow: a status query hangs
        client.request_gate.clear()  # and so does a request
        await pilot.pause(0.5)  # ten refresh periods
        app.query_one("#robots").focus()
        started = time.monotonic()
        await pilot.press("t", "down", "k", "h")  # stick robot 1, kill robot 2, heal: the UI does not wait
        assert time.monotonic() - started < 2.0
        assert app.pending == ["stuck 1", "kill 2", "heal"]
        assert "pending: stuck 1 (+2 queued)" in app.sub_title, app.sub_title
        assert [line for line in log_text(app) if "pending" in line] == [
            "stuck 1: pending", "kill 2: pending (after 1 more)", "heal: pending (after 2 more)"]
        client.request_gate.set()
        await until(pilot, lambda: not app.pending, "every answer")
        assert client.requests == [("stuck", {"robot": 1}), ("kill", {"robot": 2}), ("heal", {})]  # in order
        assert sum("applied at step 568" in line for line in log_text(app)) == 3
        assert "pending" not in app.sub_title
        client.status_gate.set()
        await pilot.press("colon", *":isolate 2", "enter")  # a leading ':' (the key that focused it) is fine
        await until(pilot, lambda: ("isolate", {"robot": 2}) in client.requests, "the typed command")
        await pilot.press("escape", "q")  # back to the table, where q quits
        await until(pilot, lambda: not app.is_running, "the panel closing")

    run(scenario, client)
    assert client.max_in_flight == 1, client.max_in_flight  # never a pile of queries on a slow orchestrator


def test_silence_is_one_line_and_the_header_says_for_how_long() -> None:
    client = FakeClient()

    async def scenario(app: PanelApp, pilot: Any) -> None:
        await until(pilot, lambda: app.doc is not None, "a status")
        client.silent = True
        await until(pilot, lambda: "no answer for" in app.title, "the silence")  # after SILENT_AFTER_S
        calls = client.status_calls
        await until(pilot, lambda: client.status_calls > calls + 5, "more polls")
        assert sum("no answer from the orchestrator" in line for line in log_text(app)) == 1, log_text(app)
        client.silent = False
        await until(pilot, lambda: "answers again" in " ".join(log_text(app)), "the orchestrator back")
        await until(pilot, lambda: "no answer" not in app.title, "a clean header")

    run(scenario, client)


@pytest.mark.parametrize(("reason", "state", "title"), [
    ("completed", "completed", "the run completed at step 1200 of 1200"),
    ("interrupted", "interrupted", "the run was interrupted at step 601 of 1200"),
    ("failed: robot 3 (pid 7) exited with code 1 before the run ended", "failed",
     "the run failed (robot 3 (pid 7) exited with code 1 before the run ended) at step 601 of 1200"),
    (None, "interrupted", "the run was interrupted at step 601 of 1200")])  # its stop not seen: run.json says
def test_when_the_run_ends_the_header_says_how_and_polling_stops(tmp_path: Path, reason: str | None, state: str,
                                                               title: str) -> None:
    (tmp_path / "run.json").write_text(json.dumps({"state": state, "last_step": 601}))
    client = FakeClient(run_dir=tmp_path)

    async def scenario(app: PanelApp, pilot: Any) -> None:
        await until(pilot, lambda: app.doc is not None, "a status")
        client.end = RunEnd(reason, gone=False)
        if reason is not None:
            await until(pilot, lambda: app.ended is not None, "the stop")
            assert app.sub_title == "writing the results"
        client.end = RunEnd(reason, gone=True)
        await until(pilot, lambda: app.ended is not None and app.ended.gone, "the orchestrator gone")
        assert app.title == title, app.title
        assert app.sub_title == f"results written to {tmp_path}"
        calls = client.status_calls
        await pilot.pause(0.5)
        assert client.status_calls == calls  # nothing polls an ended run
        app.query_one("#robots").focus()
        await pilot.press("k")
        assert "kill 1: the run has ended; nothing to change" in log_text(app)[-1]
        assert not any("no answer" in line for line in log_text(app))

    run(scenario, client)


def shown(app: PanelApp) -> str:
    return html.unescape(app.export_screenshot()).replace("\xa0", " ")


@pytest.mark.parametrize("size", [(80, 24), (160, 50)], ids=["80x24", "160x50"])
def test_it_fits_the_terminal_cuts_no_column_and_wraps_nothing(size: tuple[int, int], tmp_path: Path) -> None:
    client = FakeClient()

    async def scenario(app: PanelApp, pilot: Any) -> None:
        await until(pilot, lambda: app.doc is not None, "a status")
        await pilot.pause(0.3)  # a few refreshes at the final layout
        table = app.query_one("#robots", DataTable)
        headers = [str(c.label) for c in table.ordered_columns]
        assert {"robot", "state", "step", "p99 ms", "err m"} <= set(headers), headers
        assert table.virtual_size.width <= table.size.width, (table.virtual_size, table.size)  # nothing cut off
        hidden = app.query_one("#hidden", Static)
        if size[0] >= 160:
            assert headers == [h for h, _ in COLUMNS] and not hidden.display
        else:
            dropped = [h for h, _ in COLUMNS if h not in headers]
            assert dropped and hidden.display and str(hidden.render()) == (
                f"not shown at this width: {', '.join(dropped)}")
        for pane in ("#matrix", "#faults"):
            widget = app.query_one(pane, Static)
            rendered = widget.render()
            text = rendered.plain if isinstance(rendered, Text) else str(rendered)
            longest = max(len(line) for line in text.splitlines())
            assert longest <= widget.content_region.width, (pane, longest, widget.content_region.width)
            assert widget.size.height >= len(text.splitlines()), pane  # every line on its own row: no wrap
        faults = str(app.query_one("#faults", Static).render())
        assert faults.splitlines()[0] == "faults: 3 in force, 1 scheduled, 1 ended", faults
        assert "#1 " not in faults  # the crash that ended is not listed as in force
        box = app.query_one("#command", Input)
        assert len(box.placeholder) <= box.content_region.width, (box.placeholder, box.content_region.width)
        if size[0] >= 160:
            assert "drop A B" in box.placeholder and "release I" in box.placeholder
            assert "…" not in faults
        picture = shown(app)
        (tmp_path / f"panel-{size[0]}x{size[1]}.svg").write_text(app.export_screenshot())
        assert "p99 ms" in picture and "err m" in picture and "faults: 3 in force" in picture

    run(scenario, client, size=size)
