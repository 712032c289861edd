"""The live terminal panel of ``formation panel`` (textual): watch a running team, inject faults.

Floor 5 (the application). It shows, refreshed twice a second from the
orchestrator's status: per robot whether it is up or down, its step,
neighbours, counters (received, missing, stale, lost, down, rejected), the
latency p50/p99 of the estimates it receives and its own estimation error
against the world's truth; the link matrix coloured by state; and a log of
every request and its answer. Faults are injected from the command line at
the bottom (the one-shot commands' syntax: ``drop 1 2``, ``partition 1,2
3,4,5``, ``kill 3``, ``restart 3 --cold``, ...) or by keys on the robot the
table's cursor is on. Like the one-shot commands, it talks only to the
orchestrator.
"""

from __future__ import annotations

import shlex
from typing import Any

from rich.text import Text
from textual import work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import DataTable, Footer, Header, Input, RichLog, Static

from formation.panel_client import PanelClient, PanelError, isolated_text, parse_groups

__all__ = ["PanelApp", "parse_command", "run_tui"]

#: Seconds between two status refreshes.
REFRESH_S = 0.5

USAGE = ("drop A B | restore A B | loss A B P | delay A B STEPS | partition 1,2 3,4 | isolate I | heal | "
         "kill I | restart I [--cold] | stuck I | bias I BX BY.. | release I")

# Link states as the matrix shows them: (character, style).
_CELL = {"up": ("●", "green"), "dropped": ("✕", "bold red"), "lossy": ("◐", "yellow"),
         "delayed": ("◔", "cyan"), "absent": ("·", "grey42"), "down": ("○", "grey50")}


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
    if op == "heal":
        if rest:
            raise ValueError("heal takes nothing")
        return op, {}, "heal"
    raise ValueError(f"unknown command {op!r}; {USAGE}")


def link_matrix(doc: dict[str, Any]) -> Text:
    """The links of the status document as a coloured N x N matrix (rows and columns are robots)."""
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
    out.append("  ● up  ✕ dropped  ◐ lossy  ◔ delayed  ○ robot down  · no link", style="grey62")
    return out


class PanelApp(App[None]):
    """The live panel of one run (see the module docstring)."""

    TITLE = "formation panel"
    CSS = """
    #top { height: 1fr; }
    #robots { width: 2fr; }
    #side { width: 38; }
    #matrix { height: auto; padding: 0 1; }
    #faults { height: 1fr; padding: 0 1; }
    #log { height: 10; border-top: solid $accent; }
    """
    BINDINGS = [
        Binding("h", "heal", "heal all"),
        Binding("k", "robot('kill')", "kill robot"),
        Binding("r", "robot('restart')", "restart robot"),
        Binding("i", "robot('isolate')", "isolate robot"),
        Binding("t", "robot('stuck')", "stick robot"),
        Binding("u", "robot('release')", "release robot"),
        Binding("colon", "command", "command"),
        Binding("q", "quit", "quit"),
    ]

    def __init__(self, client: PanelClient, refresh_s: float = REFRESH_S) -> None:
        super().__init__()
        self.client, self.refresh_s = client, refresh_s
        self.doc: dict[str, Any] | None = None
        self.sub_title = f"namespace {client.ns}"

    def compose(self) -> ComposeResult:
        yield Header()
        with Horizontal(id="top"):
            yield DataTable(id="robots", cursor_type="row", zebra_stripes=True)
            with Vertical(id="side"):
                yield Static("", id="matrix")
                yield Static("", id="faults")
        yield RichLog(id="log", markup=True, wrap=True)
        yield Input(placeholder=USAGE, id="command")
        yield Footer()

    def on_mount(self) -> None:
        table = self.query_one("#robots", DataTable)
        table.add_columns("robot", "state", "step", "nbrs", "recv", "miss", "stale", "lost", "down",
                          "rej", "p50 ms", "p99 ms", "err m", "isolated")
        self.log_line("[b]connected[/b]; type a command below, or select a robot and press k/r/i/t/u")
        self.refresh_status()
        self.set_interval(self.refresh_s, self.refresh_status)

    # ------------------------------------------------------------------ status
    @work(thread=True, exclusive=True, group="status")
    def refresh_status(self) -> None:
        try:
            doc = self.client.status()
        except PanelError as exc:
            self.call_from_thread(self.log_line, f"[red]{exc}[/red]")
            return
        self.call_from_thread(self.show, doc)

    def show(self, doc: dict[str, Any]) -> None:
        self.doc = doc
        self.title = (f"formation panel: step {doc['step']} of {doc['n_steps']} (t = {doc['t']:.2f} s, "
                      f"{doc['clock']} clock)")
        table = self.query_one("#robots", DataTable)
        cursor = table.cursor_row
        table.clear()
        for rid, r in doc["robots"].items():
            c = r.get("counters", {})
            lat = r.get("latency_us") or {}
            state = Text("down", style="bold red") if r["down"] else (
                Text("up", style="green") if r.get("alive") else Text("gone", style="yellow"))
            err = r.get("error")
            table.add_row(rid, state, str(r.get("last_step", "-")), ",".join(map(str, r.get("neighbours", []))),
                          str(c.get("received", "-")), str(c.get("missing", "-")), str(c.get("stale", "-")),
                          str(c.get("lost", "-")), str(c.get("down", "-")),
                          str(sum(c.get("rejected", {}).values())) if c else "-",
                          f"{lat['p50'] / 1e3:.2f}" if lat else "-", f"{lat['p99'] / 1e3:.2f}" if lat else "-",
                          "-" if err is None else f"{err:.4f}",
                          Text(isolated_text(r), style="bold red" if r.get("isolated_by") or r.get("excluded")
                               else "") if doc.get("fdi") else "", key=rid)
        if cursor is not None and 0 <= cursor < table.row_count:
            table.move_cursor(row=cursor)
        self.query_one("#matrix", Static).update(link_matrix(doc))
        live = [f for f in doc["faults"] if f["source"] != "scenario"]
        lines = [f"schedule version {doc['version']}: {len(doc['faults'])} faults, {len(live)} live"]
        lines += [f"  #{f['id']} {f['table']} {_describe(f['entry'])} ({f['source']})" for f in live[-8:]]
        self.query_one("#faults", Static).update("\n".join(lines))

    def log_line(self, text: str) -> None:
        self.query_one("#log", RichLog).write(text)

    # ------------------------------------------------------------------ requests
    def on_input_submitted(self, event: Input.Submitted) -> None:
        text = event.value.strip()
        event.input.value = ""
        if not text:
            return
        try:
            op, args, label = parse_command(text)
        except ValueError as exc:
            self.log_line(f"[red]{exc}[/red]")
            return
        self.send(op, args, label)

    @work(thread=True, group="requests")
    def send(self, op: str, args: dict[str, Any], label: str) -> None:
        try:
            reply = self.client.request(op, **args)
        except PanelError as exc:
            self.call_from_thread(self.log_line, f"[red]{label}: {exc}[/red]")
            return
        if reply["ok"]:
            events = (reply.get("data") or {}).get("events", [])
            text = (f"[green]{label}[/green]: applied at step {reply.get('step')} "
                    f"({len(events)} fault event{'s' if len(events) != 1 else ''})")
        else:
            text = f"[red]{label}: refused: {reply.get('reason')}[/red]"
        self.call_from_thread(self.log_line, text)
        self.call_from_thread(self.refresh_status)

    def selected_robot(self) -> int | None:
        table = self.query_one("#robots", DataTable)
        if table.row_count == 0 or table.cursor_row is None:
            return None
        return int(table.coordinate_to_cell_key(table.cursor_coordinate).row_key.value)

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


def _describe(entry: dict[str, Any]) -> str:
    if "link" in entry:
        extra = f" p={entry['p']:g}" if "p" in entry else f" {entry['steps']} steps" if "steps" in entry else ""
        what = f"{entry['kind']} {entry['link'][0]}-{entry['link'][1]}{extra}"
    elif "at" in entry:
        what = f"crash {entry['agent']}"
    else:
        what = f"{entry['kind']} {entry['agent']}"
    start = entry.get("start", entry.get("at"))
    end = entry.get("end", entry.get("restart"))
    return f"{what} from {start:.2f} s" + (f" to {end:.2f} s" if end is not None else "")


def run_tui(client: PanelClient) -> None:
    """Run the live panel until the user quits."""
    PanelApp(client).run()
