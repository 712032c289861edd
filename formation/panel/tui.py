"""The live terminal panel of ``formation panel`` (textual): watch a running team, inject faults.

Floor 5 (the application). It shows, refreshed twice a second from the
orchestrator's status: per robot whether it is up or down, its step,
neighbours, counters (received, missing, stale, lost, down, rejected: too far
ahead or invalid), the latency p50/p99 of the estimates it receives and its
own estimation error against the world's truth; the link matrix coloured by
state; the faults in force and scheduled; and a log of every request and its
answer. Faults are injected from the command line at the bottom (the
one-shot commands' syntax: ``drop 1 2``, ``partition 1,2 3,4,5``, ``kill 3``,
``restart 3 --cold``, ...) or by keys on the robot the table's cursor is on.
Like the one-shot commands, it talks only to the orchestrator.

Nothing that waits for the network runs on the UI's event loop: one thread
polls the status (one query in flight at a time, never a pile of them), one
thread sends the requests in the order they were made, each shown as pending
until it is answered; both hand their results to the UI as messages. When the
run ends (the orchestrator's ``stop``, then its alive token going) the header
says so and how, and polling stops. The layout follows the terminal: from 80
columns the robot table drops its least needed columns (and says which)
rather than cut them, and below 120 columns the matrix and the faults go under
the table.
"""

from __future__ import annotations

import math
import queue
import shlex
import threading
import time
from typing import Any

from rich.text import Text
from textual import events
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.message import Message
from textual.widgets import DataTable, Footer, Header, Input, RichLog, Static

from formation.faults.desk import TIMED_OPS
from formation.panel.client import (
    PanelClient,
    PanelError,
    RunEnd,
    fault_lines,
    isolated_text,
    lie_args,
    parse_groups,
    rejections,
    shows_isolated,
)

__all__ = ["PanelApp", "parse_command", "run_tui"]

#: Seconds between two status refreshes.
REFRESH_S = 0.5
#: The longest a status query waits for the orchestrator [s]; longer, the header says how long it has been silent.
STATUS_TIMEOUT_S = 3.0
#: The orchestrator is said to be silent once it has not answered for this long [s] (a run that ends
#: stops answering a moment before its stop arrives: that is not silence).
SILENT_AFTER_S = 3.0
#: Beside the table, the matrix and the faults take between these many columns, as their lines need.
SIDE_MIN_COLUMNS, SIDE_MAX_COLUMNS = 30, 58
#: Below this many columns the matrix and the faults go under the robot table.
WIDE_MIN_COLUMNS = 120

USAGE = ("drop A B | restore A B | loss A B P | delay A B STEPS | burst A B G2B B2G | jitter A B MS | "
         "partition 1,2 3,4 | isolate I | heal | kill I | restart I [--cold] | stuck I | bias I BX BY.. | "
         "sensor I BX BY.. | drift I RX RY.. | noise I STD | "
         "lie I [V..] [--mode drift|noise|frozen|accuse] [--blocks 1,2|all] [--accuse 2,4] [--forge A:V] "
         "[--excuse Z] [--false-fdi 1] | release I; "
         "a fault ends by itself with --for S")
#: The command line's placeholder, the longest that fits.
PLACEHOLDERS = (USAGE,
                "drop A B | loss A B P | delay A B N | partition 1,2 3,4 | isolate I | kill I | restart I | "
                "stuck I | bias I BX BY | release I | heal | help",
                "a command: drop 1 2, kill 3, heal, ... (help lists them)",
                "a command (help)")

# Link states as the matrix shows them: (character, style).
_CELL = {"up": ("●", "green"), "dropped": ("✕", "bold red"), "lossy": ("◐", "yellow"),
         "delayed": ("◔", "cyan"), "absent": ("·", "grey42"), "down": ("○", "grey50")}

#: The robot table's columns: (header, priority); the lowest priorities go first when the table is too wide.
COLUMNS = (("robot", 99), ("state", 98), ("step", 97), ("nbrs", 80), ("recv", 85), ("miss", 70),
           ("stale", 60), ("lost", 40), ("down", 65), ("ahead", 45), ("invalid", 55), ("p50 ms", 30),
           ("p99 ms", 90), ("err m", 95), ("isolated", 92))


def parse_command(text: str) -> tuple[str, dict[str, Any], str]:
    """``"drop 1 2"`` -> ``("drop", {"a": 1, "b": 2}, "drop 1 2")``; the one-shot commands' syntax.

    Raises
    ------
    ValueError
        With a one-line reason naming what is wrong.
    """
    words = shlex.split(text)
    if not words:
        raise ValueError("empty command")
    op, rest = words[0], words[1:]
    for_s, rest = _take_option(op, rest, "--for")
    if for_s is None:
        return _parse_words(op, rest)
    if op not in TIMED_OPS:
        raise ValueError(f"{op} takes no --for: only a command that applies a fault ends by itself")
    try:
        seconds = float(for_s)
    except ValueError as exc:
        raise ValueError(f"--for {for_s}: not a number of seconds") from exc
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"--for {for_s}: must be a number of seconds > 0")
    op, args, label = _parse_words(op, rest)
    return op, {**args, "for": seconds}, f"{label} --for {seconds:g}"


def _take_option(op: str, words: list[str], name: str) -> tuple[str | None, list[str]]:
    """``--name V`` (or ``--name=V``) taken out of ``words``: (V or None, the other words)."""
    for k, w in enumerate(words):
        if w == name:
            if k + 1 >= len(words):
                raise ValueError(f"{op}: {name} needs a value")
            return words[k + 1], words[:k] + words[k + 2:]
        if w.startswith(name + "="):
            return w.split("=", 1)[1], words[:k] + words[k + 1:]
    return None, words


def _numbers(op: str, words: list[str]) -> list[float]:
    try:
        return [float(v) for v in words]
    except ValueError as exc:
        raise ValueError(f"{op}: {' '.join(words)} are not numbers") from exc


def _parse_words(op: str, rest: list[str]) -> tuple[str, dict[str, Any], str]:

    def ints(count: int) -> list[int]:
        if len(rest) != count:
            raise ValueError(f"{op} takes {count} robot id{'s' if count > 1 else ''}; got {' '.join(rest) or 'none'}")
        try:
            return [int(v) for v in rest]
        except ValueError as exc:
            raise ValueError(f"{op}: {' '.join(rest)} are not robot ids") from exc

    if op in ("drop", "restore"):
        a, b = ints(2)
        return op, {"a": a, "b": b}, f"{op} {a} {b}"
    if op in ("loss", "delay"):
        if len(rest) != 3:
            raise ValueError(f"{op} takes A B {'P' if op == 'loss' else 'STEPS'}")
        try:
            a, b = int(rest[0]), int(rest[1])
            value: float | int = float(rest[2]) if op == "loss" else int(rest[2])
        except ValueError as exc:
            raise ValueError(f"{op}: {' '.join(rest)} are not numbers") from exc
        key = "p" if op == "loss" else "steps"
        return op, {"a": a, "b": b, key: value}, f"{op} {a} {b} {value:g}"
    if op == "partition":
        if not rest:
            raise ValueError("partition takes groups, e.g. partition 1,2 3,4,5")
        try:
            groups = parse_groups(tuple(rest))
        except Exception as exc:  # click.BadParameter
            raise ValueError(str(exc)) from exc
        return op, {"groups": groups}, f"partition {' '.join(rest)}"
    if op in ("isolate", "kill", "stuck", "release"):
        (i,) = ints(1)
        return op, {"robot": i}, f"{op} {i}"
    if op == "restart":
        cold = "--cold" in rest
        rest = [w for w in rest if w != "--cold"]
        (i,) = ints(1)
        return op, {"robot": i, "cold": cold}, f"restart {i}{' --cold' if cold else ''}"
    if op == "bias":
        if len(rest) < 2:
            raise ValueError("bias takes I BX BY ...")
        try:
            i, bias = int(rest[0]), [float(v) for v in rest[1:]]
        except ValueError as exc:
            raise ValueError(f"bias: {' '.join(rest)} are not numbers") from exc
        return op, {"robot": i, "bias": bias}, f"bias {i} {' '.join(f'{b:g}' for b in bias)}"
    if op == "lie":
        options: dict[str, str | None] = {}
        for name in ("--mode", "--blocks", "--accuse", "--forge", "--excuse", "--false-fdi", "--forge-fdi"):
            options[name], rest = _take_option(op, rest, name)
        if not rest:
            raise ValueError("lie takes I [V ...] [--mode MODE] [--blocks 1,2|all] [--accuse 2,4] [--forge A:V,...] "
                             "[--excuse Z] [--false-fdi 1,2] [--forge-fdi 1]")
        excuse = options["--excuse"]
        try:
            score = None if excuse is None else float(excuse)
        except ValueError as exc:
            raise ValueError(f"lie: --excuse {excuse} is not a number") from exc
        try:
            i = int(rest[0])
        except ValueError as exc:
            raise ValueError(f"lie: {rest[0]} is not a robot id") from exc
        return (op, *lie_args(i, _numbers(op, rest[1:]), options["--mode"] or "offset", options["--blocks"],
                              options["--accuse"], options["--forge"], score, options["--false-fdi"],
                              options["--forge-fdi"]))
    if op in ("sensor", "drift"):
        if len(rest) < 2:
            raise ValueError(f"{op} takes I and one number per coordinate")
        try:
            i = int(rest[0])
        except ValueError as exc:
            raise ValueError(f"{op}: {rest[0]} is not a robot id") from exc
        vector = _numbers(op, rest[1:])
        key = {"sensor": "bias", "drift": "rate"}[op]
        return op, {"robot": i, key: vector}, f"{op} {i} {' '.join(f'{v:g}' for v in vector)}"
    if op == "noise":
        if len(rest) != 2:
            raise ValueError("noise takes I STD")
        try:
            i = int(rest[0])
        except ValueError as exc:
            raise ValueError(f"noise: {rest[0]} is not a robot id") from exc
        (std,) = _numbers(op, rest[1:])
        return op, {"robot": i, "std": std}, f"noise {i} {std:g}"
    if op in ("burst", "jitter"):
        want = 4 if op == "burst" else 3
        if len(rest) != want:
            raise ValueError("burst takes A B G2B B2G" if op == "burst" else "jitter takes A B MS")
        try:
            a, b = int(rest[0]), int(rest[1])
        except ValueError as exc:
            raise ValueError(f"{op}: {rest[0]} {rest[1]} are not robot ids") from exc
        values = _numbers(op, rest[2:])
        if op == "burst":
            return op, {"a": a, "b": b, "p_good_to_bad": values[0], "p_bad_to_good": values[1]}, \
                f"burst {a} {b} {values[0]:g} {values[1]:g}"
        return op, {"a": a, "b": b, "max_ms": values[0]}, f"jitter {a} {b} {values[0]:g}"
    if op == "heal":
        if rest:
            raise ValueError("heal takes nothing")
        return op, {}, "heal"
    raise ValueError(f"unknown command {op!r}; {USAGE}")


def link_matrix(doc: dict[str, Any], narrow: bool = False) -> Text:
    """The links of the status document as a coloured N x N matrix (rows and columns are robots).

    Its legend takes two short lines, three when ``narrow`` (beside the faults under the table).
    """
    n = len(doc["robots"])
    state = {}
    for link in doc["links"]:
        text = link["state"]
        kind = ("down" if "robot down" in text else "dropped" if text.startswith("dropped")
                else "lossy" if text.startswith("lossy") else "delayed" if text.startswith("delayed")
                else "absent" if text.startswith("absent") else "up")
        state[(link["a"], link["b"])] = state[(link["b"], link["a"])] = kind
    out = Text("    " + "".join(f"{j:>3}" for j in range(1, n + 1)) + "\n")
    for i in range(1, n + 1):
        out.append(f"{i:>3} ")
        for j in range(1, n + 1):
            char, style = ("─", "grey30") if i == j else _CELL[state.get((i, j), "absent")]
            out.append(f"{char:>3}", style=style)
        out.append("\n")
    legend = ("● up  ✕ dropped\n◐ lossy  ◔ delayed\n○ down  · no link" if narrow
              else "● up  ✕ dropped  ◐ lossy\n◔ delayed  ○ robot down  · no link")
    out.append(legend, style="grey62")  # short lines: the legend never wraps
    return out


def robot_cells(doc: dict[str, Any]) -> list[tuple[str, dict[str, str | Text]]]:
    """Every robot's cells of the table, by column header."""
    rows = []
    for rid, r in doc["robots"].items():
        c = r.get("counters", {})
        lat = r.get("latency_us") or {}
        ahead, invalid = rejections(c) if c else ("-", "-")
        err = r.get("error")
        cells: dict[str, str | Text] = {
            "robot": rid,
            "state": Text("down", style="bold red") if r["down"] else (
                Text("up", style="green") if r.get("alive") else
                Text("absent", style="yellow") if r.get("absent_since_step") is not None else
                Text("gone", style="yellow")),
            "step": str(r.get("last_step", "-")), "nbrs": ",".join(map(str, r.get("neighbours", []))),
            "recv": str(c.get("received", "-")), "miss": str(c.get("missing", "-")),
            "stale": str(c.get("stale", "-")), "lost": str(c.get("lost", "-")), "down": str(c.get("down", "-")),
            "ahead": str(ahead), "invalid": str(invalid),
            "p50 ms": f"{lat['p50'] / 1e3:.2f}" if lat else "-", "p99 ms": f"{lat['p99'] / 1e3:.2f}" if lat else "-",
            "err m": "-" if err is None else f"{err:.4f}"}
        if shows_isolated(doc):  # fault detection or the blocklist on: who isolated (or blocklisted, accused)
            # this robot, or whether the team excluded it
            cells["isolated"] = Text(isolated_text(r), style="bold red" if r.get("isolated_by") or r.get("excluded")
                                     or r.get("blocklisted_by") else "yellow" if r.get("accused_by") else "")
        rows.append((rid, cells))
    return rows


def fitting_columns(rows: list[tuple[str, dict[str, Any]]], width: int, padding: int = 1) -> list[str]:
    """The columns (in table order) that fit ``width`` cells, dropping the least needed first; only those the
    rows have (``isolated`` only with fault detection or the blocklist)."""
    present = [(h, p) for h, p in COLUMNS if not rows or all(h in cells for _, cells in rows)]
    need = {h: max([len(h), *(len(str(cells[h])) for _, cells in rows)]) + 2 * padding for h, _ in present}
    chosen: set[str] = set()
    used = 0
    for header, _ in sorted(present, key=lambda c: -c[1]):
        if used + need[header] <= width:
            chosen.add(header)
            used += need[header]
    return [h for h, _ in COLUMNS if h in chosen]


class StatusArrived(Message):
    """The status thread's newest status document."""

    def __init__(self, doc: dict[str, Any]) -> None:
        super().__init__()
        self.doc = doc


class Silent(Message):
    """The orchestrator did not answer a status query (``since``: the monotonic time of its last answer)."""

    def __init__(self, since: float, error: str) -> None:
        super().__init__()
        self.since, self.error = since, error


class RunEnded(Message):
    """The run has ended (the orchestrator's stop), or its orchestrator has left (``end.gone``)."""

    def __init__(self, end: RunEnd) -> None:
        super().__init__()
        self.end = end


class Answered(Message):
    """The request thread's answer to one request."""

    def __init__(self, label: str, text: str) -> None:
        super().__init__()
        self.label, self.text = label, text


class RobotTable(DataTable):  # type: ignore[type-arg]
    """The robot table: its keys act on the robot its cursor is on (only while it has the focus)."""

    BINDINGS = [
        Binding("h", "app.heal", "heal"),
        Binding("k", "app.robot('kill')", "kill"),
        Binding("r", "app.robot('restart')", "restart"),
        Binding("i", "app.robot('isolate')", "isolate"),
        Binding("t", "app.robot('stuck')", "stick"),
        Binding("u", "app.robot('release')", "release"),
        Binding("colon", "app.command", "cmd"),
        Binding("question_mark", "app.help", "help"),
        Binding("q", "app.quit", "quit"),
    ]


class PanelApp(App[None]):
    """The live panel of one run (see the module docstring)."""

    TITLE = "formation panel"
    ENABLE_COMMAND_PALETTE = False  # its footer key would cover the panel's own at 80 columns
    CSS = """
    #columns { height: 1fr; }
    #main { width: 1fr; }
    #robots { height: 1fr; }
    #hidden { height: 1; color: $text-muted; display: none; }
    #side { width: 58; }
    #matrix { height: auto; width: auto; padding: 0 1; }
    #faults { height: 1fr; padding: 0 1; }
    #log { height: 10; border-top: solid $accent; }
    PanelApp.narrow #columns { layout: vertical; height: auto; max-height: 75%; }
    PanelApp.narrow #main { width: 1fr; height: auto; }
    PanelApp.narrow #robots { height: auto; max-height: 12; }
    PanelApp.narrow #side { width: 1fr; height: auto; layout: horizontal; }
    PanelApp.narrow #faults { width: 1fr; height: auto; }
    PanelApp.narrow #log { height: 1fr; min-height: 3; }
    """
    # The keys that act on a robot live on the table (RobotTable): typed into the command line, a letter is
    # a letter, never a fault. Escape leaves the command line for the table.
    BINDINGS = [
        Binding("escape", "table", "robot table"),
    ]

    def __init__(self, client: PanelClient, refresh_s: float = REFRESH_S) -> None:
        super().__init__()
        self.client, self.refresh_s = client, refresh_s
        self.doc: dict[str, Any] | None = None
        self.ended: RunEnd | None = None  # how the run ended, once it has
        self.pending: list[str] = []  # the requests sent and not answered yet, oldest (in flight) first
        self._requests: queue.Queue[tuple[str, dict[str, Any], str] | None] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._silent: tuple[float, str] | None = None  # the orchestrator has not answered since (time, error)
        self._columns: list[str] = []  # the table as built: its columns, rows and cells
        self._row_keys: list[str] = []
        self._cells: dict[str, dict[str, Any]] = {}
        self._shown: dict[str, str] = {}  # what each pane shows now
        self._status_line = ""
        self.sub_title = client.ns

    def compose(self) -> ComposeResult:
        yield Header()
        with Horizontal(id="columns"):
            with Vertical(id="main"):
                yield RobotTable(id="robots", cursor_type="row", zebra_stripes=True)
                yield Static("", id="hidden")
            with Vertical(id="side"):
                yield Static("", id="matrix")
                yield Static("", id="faults")
        yield RichLog(id="log", markup=True, wrap=True)
        yield Input(placeholder=PLACEHOLDERS[-1], id="command")
        yield Footer()

    def on_mount(self) -> None:
        self._layout_for(self.size.width)
        self.query_one("#command", Input).focus()  # what a user types first is a command, never a hotkey
        # once laid out: a line written before wraps at a width of its own
        self.call_after_refresh(self.log_line, "[b]connected[/b]; type a command (help lists them); Escape goes "
                                               "to the robot table, whose keys k r i t u act on the selected "
                                               "robot (: comes back here)")
        for target in (self._poll_status, self._send_requests):
            thread = threading.Thread(target=target, name=f"panel-{target.__name__}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def on_unmount(self) -> None:
        self.stop_threads()

    def stop_threads(self, timeout: float = STATUS_TIMEOUT_S + 0.5) -> None:
        """Stop the status and request threads (a query in flight ends by its timeout)."""
        self._stop.set()
        self._requests.put(None)
        for thread in self._threads:
            thread.join(timeout)

    def on_resize(self, event: events.Resize) -> None:
        if not self._showing():
            return
        self._layout_for(event.size.width)
        if self.doc is not None:
            self._show(self.doc)

    def _layout_for(self, width: int) -> None:
        self.set_class(width < WIDE_MIN_COLUMNS, "narrow")
        if width < WIDE_MIN_COLUMNS:
            self.query_one("#side").styles.width = None  # the stylesheet's: under the table, all the width
        box = self.query_one("#command", Input)
        room = max(width - 6, 1)  # borders and padding of the input
        box.placeholder = next((p for p in PLACEHOLDERS if len(p) <= room), PLACEHOLDERS[-1])

    # ------------------------------------------------------------------ threads (no UI work here)
    def _poll_status(self) -> None:
        """The status thread: one query at a time; after the run's end, only the end."""
        try:
            self.client.watch_run()
        except Exception as exc:  # noqa: BLE001 - a closed session: the panel still shows what it has
            self.post_message(Silent(time.monotonic(), f"cannot watch the run: {exc}"))
        last = time.monotonic()
        while not self._stop.is_set():
            try:
                end = self.client.run_end()
                if end is not None:
                    self.post_message(RunEnded(end))
                    if end.gone:
                        return
                else:
                    self.post_message(StatusArrived(self.client.status(timeout=min(STATUS_TIMEOUT_S,
                                                                             self.client.timeout))))
                    last = time.monotonic()
            except PanelError as exc:
                end = self.client.run_end()  # an ending run stops answering a moment before its stop lands
                if end is not None:
                    continue
                if time.monotonic() - last >= SILENT_AFTER_S:
                    self.post_message(Silent(last, str(exc)))
            except Exception as exc:  # noqa: BLE001 - the session closed under us (the app is quitting)
                if not self._stop.is_set():
                    self.post_message(Silent(last, f"{type(exc).__name__}: {exc}"))
                return
            self._stop.wait(self.refresh_s)

    def _send_requests(self) -> None:
        """The request thread: one request at a time, in the order they were made."""
        while (item := self._requests.get()) is not None:
            op, args, label = item
            started = time.monotonic()
            try:
                reply = self.client.request(op, **args)
            except PanelError as exc:
                text = f"[red]{label}: {exc}[/red]"
            except Exception as exc:  # noqa: BLE001 - the session closed under us
                text = f"[red]{label}: {type(exc).__name__}: {exc}[/red]"
            else:
                took = f" ({time.monotonic() - started:.1f} s)"
                if reply["ok"]:
                    events = (reply.get("data") or {}).get("events", [])
                    text = (f"[green]{label}[/green]: applied at step {reply.get('step')} "
                            f"({len(events)} fault event{'s' if len(events) != 1 else ''}){took}")
                else:
                    text = f"[red]{label}: refused: {reply.get('reason')}[/red]{took}"
            self.post_message(Answered(label, text))

    # ------------------------------------------------------------------ what the threads report
    def on_status_arrived(self, message: StatusArrived) -> None:
        if not self._showing():
            return
        if self._silent is not None:
            self.log_line("the orchestrator answers again")
            self._silent = None
        if self.ended is None:
            self.doc = message.doc
            self._show(message.doc)

    def on_silent(self, message: Silent) -> None:
        if not self._showing():
            return
        if self.ended is not None:
            return
        if self._silent is None:  # one line when it goes quiet, not one per poll
            self.log_line(f"[yellow]{message.error}[/yellow]")
        self._silent = (message.since, message.error)
        self._update_header()

    def on_run_ended(self, message: RunEnded) -> None:
        if not self._showing():
            return
        first = self.ended is None
        self.ended = message.end
        doc = self.doc or {}
        text = message.end.describe(self.client.run_dir, doc.get("n_steps"), doc.get("step"))
        if first:
            self.log_line(f"[b]{text}[/b]" + ("" if message.end.gone else "; the orchestrator is writing the results"))
        if message.end.gone:
            where = f"; results in {self.client.run_dir}" if self.client.run_dir is not None else ""
            self.log_line(f"the orchestrator has left{where}")
        self._update_header()

    def on_answered(self, message: Answered) -> None:
        if not self._showing():
            return
        if message.label in self.pending:
            self.pending.remove(message.label)
        self.log_line(message.text)
        self._update_header()

    # ------------------------------------------------------------------ showing
    def _showing(self) -> bool:
        """Whether the widgets are there (a thread's message may land while the app closes)."""
        # every pane _show touches: closing removes them one by one, the log is not always the first to go
        return all(self.query(f"#{name}") for name in ("log", "robots", "hidden", "side", "matrix", "faults"))

    def _update_header(self) -> None:
        if self.ended is not None:
            doc = self.doc or {}
            self.title = self.ended.describe(self.client.run_dir, doc.get("n_steps"), doc.get("step"))
            self.sub_title = ("results written" + (f" to {self.client.run_dir}" if self.client.run_dir else "")
                              if self.ended.gone else "writing the results")
            return
        title = self._status_line or "waiting for the run's status"
        if self._silent is not None:
            title += f" · no answer for {time.monotonic() - self._silent[0]:.0f} s"
        self.title = title
        pending = ""
        if self.pending:
            pending = f" · pending: {self.pending[0]}" + (f" (+{len(self.pending) - 1} queued)"
                                                          if len(self.pending) > 1 else "")
        self.sub_title = f"{self.client.ns}{pending}"

    def _show(self, doc: dict[str, Any]) -> None:
        self._status_line = f"step {doc['step']}/{doc['n_steps']} · t = {doc['t']:.2f} s · {doc['clock']} clock"
        self._update_header()
        table = self.query_one("#robots", DataTable)
        rows = robot_cells(doc)
        width = (table.size.width or self.size.width) - 2  # room for the vertical scrollbar
        columns = fitting_columns(rows, width, table.cell_padding)
        keys = [rid for rid, _ in rows]
        if columns != self._columns or keys != self._row_keys:  # the table's shape changed: build it again
            cursor = table.cursor_row
            table.clear(columns=columns != self._columns)
            if columns != self._columns:
                for header in columns:
                    table.add_column(header, key=header)
                hidden = [h for h, _ in COLUMNS if h not in columns and rows and h in rows[0][1]]
                note = self.query_one("#hidden", Static)
                note.update(f"not shown at this width: {', '.join(hidden)}" if hidden else "")
                note.display = bool(hidden)
            for rid, cells in rows:
                table.add_row(*(cells[h] for h in columns), key=rid)
            if cursor is not None and 0 <= cursor < table.row_count:
                table.move_cursor(row=cursor)
            self._columns, self._row_keys, self._cells = columns, keys, dict(rows)
        else:  # the same rows: only the cells that changed (cheap, and the cursor stays where it is)
            for rid, cells in rows:
                before = self._cells.get(rid, {})
                for header in columns:
                    if str(cells[header]) != str(before.get(header)):
                        table.update_cell(rid, header, cells[header])
                self._cells[rid] = cells
        matrix = link_matrix(doc, narrow=self.has_class("narrow"))
        self._update_static("#matrix", matrix)
        faults = self.query_one("#faults", Static)
        if not self.has_class("narrow"):  # beside the table: as wide as its lines need, the table gets the rest
            widest = max(len(line) for line in [*matrix.plain.splitlines(), *fault_lines(doc)])
            self.query_one("#side").styles.width = min(max(widest + 4, SIDE_MIN_COLUMNS), SIDE_MAX_COLUMNS)
        self._update_static("#faults", "\n".join(fault_lines(doc, max((faults.size.width or 40) - 2, 20))))

    def _update_static(self, selector: str, content: str | Text) -> None:
        """Update a pane only when what it shows changed."""
        key = content.plain + str(content.spans) if isinstance(content, Text) else content
        if self._shown.get(selector) != key:
            self._shown[selector] = key
            self.query_one(selector, Static).update(content)

    def log_line(self, text: str) -> None:
        self.query_one("#log", RichLog).write(text)

    # ------------------------------------------------------------------ requests
    def on_input_submitted(self, event: Input.Submitted) -> None:
        text = event.value.strip().removeprefix(":").strip()  # ":kill 3", as after the key that focuses it
        event.input.value = ""
        if not text:
            return
        if text in ("help", "?"):
            self.action_help()
            return
        try:
            op, args, label = parse_command(text)
        except ValueError as exc:
            self.log_line(f"[red]{exc}[/red]")
            return
        self.send(op, args, label)

    def send(self, op: str, args: dict[str, Any], label: str) -> None:
        """Queue a request for the request thread; it shows as pending until answered."""
        if self.ended is not None:
            self.log_line(f"[red]{label}: the run has ended; nothing to change[/red]")
            return
        self.pending.append(label)
        self.log_line(f"{label}: pending" + (f" (after {len(self.pending) - 1} more)" if len(self.pending) > 1
                                              else ""))
        self._update_header()
        self._requests.put((op, args, label))

    def selected_robot(self) -> int | None:
        table = self.query_one("#robots", DataTable)
        if table.row_count == 0 or table.cursor_row is None:
            return None
        rid = table.coordinate_to_cell_key(table.cursor_coordinate).row_key.value
        assert rid is not None  # every row is added with its robot id as its key
        return int(rid)

    def action_robot(self, op: str) -> None:
        robot = self.selected_robot()
        if robot is None:
            self.log_line("[red]no robot selected[/red]")
            return
        self.send(op, {"robot": robot}, f"{op} {robot}")

    def action_heal(self) -> None:
        self.send("heal", {}, "heal")

    def action_command(self) -> None:
        self.query_one("#command", Input).focus()

    def action_table(self) -> None:
        self.query_one("#robots", DataTable).focus()

    def action_help(self) -> None:
        self.log_line("commands: " + USAGE.replace(" | ", ", "))
        self.log_line("keys in the robot table (Escape goes there), on the selected robot: k kill, r restart, "
                      "i isolate, t stick, u release; h heals all, : types a command, q quits")


def run_tui(client: PanelClient) -> None:
    """Run the live panel until the user quits."""
    app = PanelApp(client)
    try:
        app.run()
    finally:
        app.stop_threads()
