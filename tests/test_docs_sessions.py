"""The manual's worked panel sessions, typed as written against a real run of the paper's experiment.

Two ``console`` blocks of the manual are sessions a user types while a team
runs in real time: ``docs/faults.md`` (every panel command against
``formation run`` in another terminal: here the README's first command,
``formation run --out runs/paper``) and ``docs/fdi.md`` (``formation run
--fdi exclude --out runs/fdi &``, then a panel that waits for step 360 and
sticks robot 3). Each ``$`` line is run by bash exactly as written, in a fresh
working directory, one after the other as a user would; a line ending in ``&``
runs in the background as the shell would run it. What each command printed
must match the first line the page shows under it, numbers aside (steps and
latencies are the run's own), and the background run must complete and
print what the page shows after its ``...``.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.e2e
NUMBER = re.compile(r"\d+(?:\.\d+)?")
LIST = re.compile(r"#(?:, #)+")


def session(page: str, marker: str) -> list[tuple[str, list[str]]]:
    """The ``console`` block of ``page`` holding ``marker``: (command, the lines shown under it)."""
    text = (ROOT / page).read_text()
    for block in re.findall(r"^```console\n(.*?)^```", text, re.S | re.M):
        if marker not in block:
            continue
        steps: list[tuple[str, list[str]]] = []
        for line in block.splitlines():
            if line.startswith("$ "):
                steps.append((line[2:], []))
            elif steps:
                steps[-1][1].append(line)
        return steps
    raise AssertionError(f"{page}: no console block with {marker!r}")


def shape(line: str) -> str:
    """A line with its numbers (and lists of them: which robots isolated one is the run's own) and runs of
    blanks folded, to compare what a run prints with what a page shows."""
    return " ".join(LIST.sub("#", NUMBER.sub("#", line)).split())


def printed(expected: str, output: str) -> bool:
    return shape(expected) in {shape(line) for line in output.splitlines()}


def own_lines(shown: list[str]) -> list[str]:
    """What a command itself prints, as the page shows it: its lines up to a ``...`` (what follows is the
    background run's) or a blank line (a status table below a header: its rows are the moment's own)."""
    out: list[str] = []
    for line in shown:
        if not line.strip() or line.strip() == "...":
            break
        out.append(line)
    return out


def shell_env() -> dict[str, str]:
    """The user's shell after the README's install: ``formation`` on the PATH."""
    bin_dir = str(Path(sys.executable).parent)
    return dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}", PYTHONUNBUFFERED="1")


def play(steps: list[tuple[str, list[str]]], cwd: Path, background: subprocess.Popen[str] | None = None,
         ) -> list[str]:
    """Run every command of ``steps`` as written; returns what went wrong (empty: all as the page shows)."""
    wrong: list[str] = []
    env = shell_env()
    for command, shown in steps:
        if command.rstrip().endswith("&"):
            continue  # started by the caller, who owns it
        proc = subprocess.run(["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True,
                              timeout=180)
        output = proc.stdout + proc.stderr
        own = own_lines(shown)
        ok_exit = proc.returncode == 0 or (own[:1] or [""])[0].startswith("Error:")
        if not ok_exit:
            wrong.append(f"`{command}` exited {proc.returncode}: {output.strip()[-500:]}")
        for line in own if ok_exit else []:
            if not printed(line, output):
                wrong.append(f"`{command}` printed {output.strip()[:500]!r}, the page shows {line!r}")
        if background is not None and background.poll() is not None:
            wrong.append(f"the run ended (exit {background.returncode}) before `{command}`")
            break
    return wrong


def readme_first_command() -> str:
    """The last part of the README's first shell command (after its install): the run it starts."""
    block = re.search(r"^```sh\n(.*?)^```", (ROOT / "README.md").read_text(), re.S | re.M)
    assert block is not None
    return block.group(1).strip().split("&&")[-1].strip().removeprefix(".venv/bin/")


def start(command: str, cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(["bash", "-c", f"exec {command}"], cwd=cwd, env=shell_env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def finish(run: subprocess.Popen[str], timeout: float) -> str:
    try:
        out, _ = run.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(run.pid, signal.SIGINT)
        out, _ = run.communicate(timeout=60)
        pytest.fail(f"the run did not end within {timeout} s: {out[-2000:]}")
    return out


def play_against(run_command: str, steps: list[tuple[str, list[str]]], cwd: Path) -> str:
    """Start ``run_command`` (the team), type ``steps`` against it, wait for it to end; returns its output."""
    run = start(run_command, cwd)
    try:
        wrong = play(steps, cwd, run)
    finally:
        out = finish(run, 300)
    assert not wrong, "\n".join(wrong)
    assert run.returncode == 0, out[-2000:]
    return out


@pytest.mark.timeout(420)
def test_the_fault_panel_session_of_the_manual_runs_as_written(tmp_path: Path) -> None:
    steps = session("docs/faults.md", "formation panel partition 1,2 3,4,5")
    # "`formation run` in one terminal": the README's first command, the paper's experiment in real time.
    first = readme_first_command()
    assert first == "formation run --out runs/paper", first
    play_against(first, steps, tmp_path)
    assert (tmp_path / "runs" / "paper" / "summary.json").is_file()


@pytest.mark.timeout(420)
def test_the_fault_detection_session_of_the_manual_runs_as_written(tmp_path: Path) -> None:
    steps = session("docs/fdi.md", "formation run --fdi exclude --out runs/fdi &")
    background = [command for command, _ in steps if command.rstrip().endswith("&")]
    assert background == ["formation run --fdi exclude --out runs/fdi &"], background
    out = play_against(background[0].rstrip().removesuffix("&").strip(), steps, tmp_path)
    # After the page's "...": what the run itself printed at its end (the FDI lines, the final errors).
    shown = next(lines for _, lines in steps if "..." in lines)
    tail = shown[shown.index("...") + 1:]
    assert tail, shown
    missing = [line for line in tail if not printed(line, out)]
    assert not missing, f"the run printed {out[-3000:]!r}; the page shows {missing}"
