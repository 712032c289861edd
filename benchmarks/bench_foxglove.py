"""Does the live Foxglove view slow the run? ``formation run`` with and without ``--foxglove``, side by side.

A script that prints Markdown tables, not a test::

    python -m benchmarks.bench_foxglove               # 3 pairs of each (about 6 minutes)
    python -m benchmarks.bench_foxglove --repeats 1   # one pair of each

Two cases, the paper's scenario with point robots: lockstep (steps/s) and
real time at 20 Hz (estimate latency p50/p99 over every robot, missed
deadlines, the orchestrator's CPU). Each case runs ``--repeats`` times
without the live view and as often with it, alternating (off, on, off, on,
...) so that a drift of the shared machine hits both alike. With the view on,
a WebSocket client (the Foxglove protocol, subprotocol ``foxglove.sdk.v1``)
subscribes to every channel the server advertises and counts what arrives,
so the server does all the work a watching user causes. The orchestrator's
CPU is the run's tree CPU minus what the world and the robots report.
Needs ``websockets`` (the test extras).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import websockets

from benchmarks._common import machine_header, median, spread
from benchmarks.bench_runtime import RunResult, latencies_ms, missed_pct, run_once, run_timeout
from bus.net import free_tcp_port
from experiment import scenario as scenario_mod

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
CONNECT_DEADLINE_S = 60.0


class Watcher:
    """A Foxglove WebSocket client in a thread: connects once the server is up, subscribes to everything."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.channels = 0
        self.messages = 0
        self.error = ""
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def __enter__(self) -> Watcher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._thread.join(30.0)

    async def _main(self) -> None:
        deadline = time.monotonic() + CONNECT_DEADLINE_S
        while True:
            try:
                ws = await websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=SUBPROTOCOLS,
                                              proxy=None, max_size=None)
                break
            except OSError:
                if time.monotonic() > deadline:
                    self.error = "the live view never came up"
                    return
                await asyncio.sleep(0.05)
        subscribed: set[int] = set()
        try:
            async for frame in ws:
                if isinstance(frame, bytes):
                    self.messages += 1
                    continue
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    subs = [{"id": ch["id"], "channelId": ch["id"]} for ch in msg["channels"]
                            if ch["id"] not in subscribed]
                    subscribed.update(s["id"] for s in subs)
                    self.channels = len(subscribed)
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        except websockets.ConnectionClosed:
            pass  # the run ended and took the server with it


def orchestrator_cpu_s(r: RunResult) -> float:
    return r.tree_cpu_s - sum(p.cpu_s for p in r.procs)


def main(repeats: int) -> int:
    print("\n".join(["# The live Foxglove view against none", "", *machine_header()]), flush=True)
    paper = scenario_mod.load("paper")
    sc = replace(paper, world=replace(paper.world, robot="point"))
    tmp = Path(tempfile.mkdtemp(prefix="bench_foxglove_"))
    rows: dict[tuple[str, bool], list[RunResult]] = {}
    watched: dict[tuple[str, bool], list[Watcher]] = {}
    failures: list[str] = []
    for clock in ("sim", "real"):
        for k in range(repeats):
            for live in (False, True):
                out = tmp / f"{clock}_{k}_{'on' if live else 'off'}"
                extra: list[str] = []
                watcher = None
                if live:
                    port = free_tcp_port()
                    extra = ["--foxglove", f"127.0.0.1:{port}"]
                    watcher = Watcher(port)
                print(f"<!-- paper, {clock} clock, live view {'on' if live else 'off'}, repeat {k + 1}, "
                      f"load {os.getloadavg()[0]:.2f} -->", file=sys.stderr, flush=True)
                if watcher is not None:
                    with watcher:
                        r = run_once("paper", "paper", sc, clock, out, run_timeout(sc, clock),
                                     f"bench-fx-{os.getpid()}/{clock}{k}{int(live)}", extra=extra)
                    watched.setdefault((clock, live), []).append(watcher)
                    if watcher.error:
                        failures.append(f"{clock} repeat {k + 1}: {watcher.error}")
                else:
                    r = run_once("paper", "paper", sc, clock, out, run_timeout(sc, clock),
                                 f"bench-fx-{os.getpid()}/{clock}{k}{int(live)}")
                if not r.ok:
                    failures.append(f"{clock} repeat {k + 1}, live {live}: {r.brief}")
                rows.setdefault((clock, live), []).append(r)

    lines = ["", "### Lockstep (`formation run --clock sim`, paper, point robots, 1200 steps)", "",
             "| live view | runs | steps/s, median (range) | orchestrator CPU [s] | client: channels, messages |",
             "|---|---|---|---|---|"]
    for live in (False, True):
        rs = rows.get(("sim", live), [])
        ws = watched.get(("sim", live), [])
        client = (f"{ws[0].channels}, {spread([w.messages for w in ws], '.0f')}" if ws else "-")
        lines.append(f"| {'on, 1 client' if live else 'off'} | {len(rs)} | "
                     f"{spread([r.steps_per_s for r in rs], '.0f')} | "
                     f"{spread([orchestrator_cpu_s(r) for r in rs], '.2f')} | {client} |")
    off, on = (median([r.steps_per_s for r in rows.get(("sim", v), [])]) for v in (False, True))
    lines += ["", f"Ratio on / off of the median steps/s: {on / off:.3f}." if off and not math.isnan(on) else ""]
    lines += ["", "### Real time at 20 Hz (`formation run --clock real`, paper, point robots, 60 s)", "",
              "| live view | runs | estimate latency p50 [ms] | p99 [ms] | missed deadlines [%] | "
              "orchestrator CPU [s] | client: channels, messages |", "|---|---|---|---|---|---|---|"]
    for live in (False, True):
        rs = rows.get(("real", live), [])
        ws = watched.get(("real", live), [])
        p50 = [median(latencies_ms(r)[0]) for r in rs]
        p99 = [max(latencies_ms(r)[1], default=math.nan) for r in rs]
        client = (f"{ws[0].channels}, {spread([w.messages for w in ws], '.0f')}" if ws else "-")
        lines.append(f"| {'on, 1 client' if live else 'off'} | {len(rs)} | {spread(p50, '.2f')} | "
                     f"{spread(p99, '.2f')} | {spread([missed_pct(r) for r in rs], '.2f')} | "
                     f"{spread([orchestrator_cpu_s(r) for r in rs], '.2f')} | {client} |")
    lines += ["", "p50 is the median over robots of each robot's p50; p99 the worst robot's p99.", ""]
    if failures:
        lines += ["Failures:", *(f"- {f}" for f in failures), ""]
    print("\n".join(lines), flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    return 1 if failures else 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each case with and without the view")
    sys.exit(main(parser.parse_args().repeats))
