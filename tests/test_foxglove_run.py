"""End-to-end: a real run's live Foxglove view (`formation run --foxglove`) and `formation export` of it."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
import pytest
import websockets
from e2e_helpers import (
    free_tcp_port,
    run_cli,
    scenario_doc,
    start_formation,
    unique_ns,
    wait_until,
    write_scenario,
)
from test_foxglove_live import DEADLINE_S, SUBPROTOCOLS, Client, protobuf_class

from formation.foxglove import export as fx

pytestmark = pytest.mark.e2e


@pytest.mark.timeout(120)
def test_a_running_team_streams_to_a_foxglove_client_and_exports_afterwards(tmp_path: Path) -> None:
    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=8.0))
    port = free_tcp_port()
    out = tmp_path / "run"
    proc = start_formation(["run", scenario, "--out", out, "--clock", "real", "--no-figures", "--namespace",
                            unique_ns("f"), "--foxglove", f"127.0.0.1:{port}"], tmp_path / "proc")
    try:
        wait_until(lambda: "Foxglove live view on ws://127.0.0.1:" in proc.stderr(), 40.0, interval=0.1,
                   what="the live view")

        async def watch() -> tuple[dict, int, int]:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                          proxy=None) as ws:
                client = Client(ws)
                await client.handshake({"/world/robots", "/errors", "/robots/1/estimate", "/links"})
                await client.subscribe("/world/robots", "/errors")
                robots = protobuf_class(client.channels["/world/robots"])
                deadline = time.monotonic() + DEADLINE_S
                seen: dict[str, int] = {}
                last_error = None
                while min(seen.get("/world/robots", 0), seen.get("/errors", 0)) < 5:
                    topic, _, payload = await client.next_message(deadline)
                    seen[topic] = seen.get(topic, 0) + 1
                    if topic == "/world/robots":
                        assert len(robots(payload).entities) == 4
                    else:
                        last_error = json.loads(payload)
                return last_error, seen["/world/robots"], seen["/errors"]

        error, n_robots, n_errors = asyncio.run(watch())
        assert {"t", "estimation_error", "centroid_error", "formation_error"} <= set(error), error
        assert error["t"] > 0 and n_robots >= 5 and n_errors >= 5
        assert proc.wait(60) == 0, proc.describe()
    finally:
        proc.cleanup()
    run = json.loads((out / "run.json").read_text())
    assert run["foxglove"] == f"ws://127.0.0.1:{port}"

    # the run wrote foxglove.mcap itself: a run directory opens in Foxglove as it is
    counts = fx.check(out / "foxglove.mcap")
    assert counts["/world/robots"] == 161 and counts["/robots/4/estimate"] == 161, counts


@pytest.mark.timeout(120)
def test_an_exported_unicycle_run_shows_every_true_heading(tmp_path: Path) -> None:
    from bus import wire
    from bus.recording import read_recording

    scenario = write_scenario(tmp_path / "s.toml", scenario_doc(duration=3.0, world={"robot": "unicycle"}))
    out = tmp_path / "run"
    r = run_cli(["run", scenario, "--out", out, "--clock", "sim", "--no-figures", "--namespace",
                 unique_ns("h")], timeout=90)
    assert r.returncode == 0, r.stderr
    assert "foxglove.mcap (open it in Foxglove)" in r.stdout, r.stdout
    truth = {}
    for m in read_recording(out / "recording.mcap"):
        if m.key.endswith("/world/truth"):
            msg = wire.decode(m.payload, kind="truth")
            truth[round(msg["t"] * 1e9)] = wire.truth_arrays(msg)[1].copy()
    scenes = [(t, msg) for topic, t, msg in fx.iter_messages(out / "foxglove.mcap") if topic == fx.ROBOTS_TOPIC]
    assert len(scenes) == 61
    turned = 0
    for t, msg in scenes:
        theta = truth[t]
        for e, th in zip(msg.entities, theta, strict=True):
            q = e.arrows[0].pose.orientation
            assert (q.z, q.w) == pytest.approx((np.sin(th / 2), np.cos(th / 2)), abs=1e-12)
        turned += bool(np.any(np.abs(theta - truth[0]) > 0.05))
    assert turned > 10  # the headings change during the run: the arrows follow
