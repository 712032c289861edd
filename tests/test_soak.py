"""End-to-end: the 3-minute version of the chaos soak (``benchmarks/soak.py``) loses nothing.

A real-time ``formation run`` of the paper's team under ``formation panel
chaos`` (every kind), cold kills from a panel script and SIGSTOP pauses; the
soak checks afterwards, from the run's history, that every killed robot came
back, that no process grew (RSS, threads, descriptors), that every record is
complete and that the lockstep run of ``replay.toml`` equals ``formation sim``
of it bit for bit. Marked ``e2e`` and not ``beside``: it runs in real time and
needs the machine to itself. Its checks do not hang on the machine's speed: a
slot a robot skipped on a loaded machine is counted as a missed deadline, not
as a loss.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.e2e


@pytest.mark.timeout(480)
def test_a_three_minute_chaos_soak_loses_nothing(tmp_path: Path) -> None:
    out = tmp_path / "soak"
    log = tmp_path / "soak.txt"
    with open(log, "w") as f:
        r = subprocess.run([sys.executable, "-m", "benchmarks.soak", "--minutes", "3", "--seed", "1",
                            "--out", str(out)], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                           stdin=subprocess.DEVNULL, timeout=460, start_new_session=True)
    text = log.read_text()
    lines = [line for line in text.splitlines() if line.strip()]
    assert r.returncode == 0, text[-4000:]
    assert lines[-1] == "lost: nothing", text[-4000:]
    table = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in lines
             if line.startswith("| ") and line.count("|") >= 3}
    applied = next(v for k, v in table.items() if k.startswith("faults applied"))
    # chaos's warm kills, the script's cold kills and the soak's own pauses all reached the record
    for kind in ("crash ", "crash (cold) ", "pause "):
        assert kind in applied + " ", applied
    back, of = table["kills: came back"].split(";")[0].split(" of ")
    assert back == of, table["kills: came back"]
    assert "largest difference x 0, xhat 0" in table["replay: lockstep run of replay.toml vs formation sim"]
