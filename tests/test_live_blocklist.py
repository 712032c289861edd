"""End-to-end, real time: a liar blocklisted while the team runs shows where a user watches it live, the live
Foxglove view's red ring and the panel's ``isolated`` column (docs/resilience.md), and on no honest robot.

``tests/test_display_blocklist.py`` checks the same displays from a finished ``formation sim`` (the export,
the preview, the status table's formatting); this one drives the real processes: ``formation run --foxglove``
with robot 3 lying by 20 cm about its own block from 21 s, a WebSocket client that watches ``/world/robots``
until robot 3's entity carries the ring, then ``formation panel status`` against the same run while it still
goes on.
"""

from __future__ import annotations

import asyncio
import json
import re
import time
from pathlib import Path

import pytest
import websockets
from e2e_helpers import free_tcp_port, paper_with, run_panel, start_formation, unique_ns, wait_until
from test_foxglove_live import SUBPROTOCOLS, Client, protobuf_class

from experiment.scenario import dumps

pytestmark = pytest.mark.e2e

LIAR = 3
#: Past the accusations' arming (``[resilience]`` arm_after, 20 s by default: the team has converged).
LIE_AT_S = 21.0
#: Long enough that the panel's status is asked while the run still goes (blocklisted about 1 s after the lie).
DURATION_S = 28.0
#: The ring must show within this long of the live view's first scene.
RING_WITHIN_S = 30.0


def _watch_until_ringed(port: int) -> tuple[set[str], str, int]:
    """Scenes of ``/world/robots`` until the liar's entity has its ring: (every robot flagged in any scene
    seen, the liar's label then, scenes seen)."""

    async def watch() -> tuple[set[str], str, int]:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, proxy=None) as ws:
            client = Client(ws)
            await client.handshake({"/world/robots"})
            await client.subscribe("/world/robots")
            robots = protobuf_class(client.channels["/world/robots"])
            deadline = time.monotonic() + RING_WITHIN_S
            flagged_ever: set[str] = set()
            scenes = 0
            while True:
                _, _, payload = await client.next_message(deadline)
                scenes += 1
                by_id = {e.texts[0].text.split()[0]: e for e in robots(payload).entities if e.texts}
                flagged = {k for k, e in by_id.items() if len(e.cylinders) == 2}  # the body and the red ring
                flagged_ever |= flagged
                if str(LIAR) in flagged:
                    return flagged_ever, by_id[str(LIAR)].texts[0].text, scenes

    return asyncio.run(watch())


@pytest.mark.timeout(150)
def test_a_liar_blocklisted_live_gets_the_red_ring_and_the_panel_names_its_blocklisters(tmp_path: Path) -> None:
    lie = {"agent": LIAR, "start": LIE_AT_S, "kind": "lie", "offset": [0.2, 0.0]}
    spec = tmp_path / "lie.toml"
    spec.write_text(dumps(paper_with(None, duration=DURATION_S, robot_faults=[lie],
                                     resilience={"mode": "blocklist"}).raw))
    port = free_tcp_port()
    out = tmp_path / "run"
    proc = start_formation(["run", spec, "--out", out, "--clock", "real", "--no-figures", "--no-export",
                            "--namespace", unique_ns("lb"), "--foxglove", f"127.0.0.1:{port}"], tmp_path / "proc")
    try:
        wait_until(lambda: "Foxglove live view on ws://127.0.0.1:" in proc.stderr(), 40.0, interval=0.1,
                   what="the live view")
        flagged_ever, label, scenes = _watch_until_ringed(port)
        assert flagged_ever == {str(LIAR)}, (flagged_ever, scenes)
        assert label == f"{LIAR} blocklisted"
        assert proc.poll() is None, "the run ended before the panel could ask: " + proc.describe()
        status = run_panel(out, "status")
        assert status.returncode == 0, status.stderr
        rows = {m.group(1): m.group(2) for m in re.finditer(r"^\s*(\d+)\s.*?\s(\S+(?: by [\d,]+)?)\s*$",
                                                             status.stdout, re.MULTILINE)}
        assert re.fullmatch(r"blocklisted by [\d,]+", rows.get(str(LIAR), "")), status.stdout
        assert {r: v for r, v in rows.items() if r != str(LIAR)} == {str(i): "-" for i in (1, 2, 4, 5)}, \
            status.stdout
        assert proc.wait(90) == 0, proc.describe()
    finally:
        proc.cleanup()
    res = json.loads((out / "summary.json").read_text())["resilience"]
    assert set(res["blocklisted"]) == {str(LIAR)} and res["false_blocklisted"] == [], res
