"""Every ``formation`` command the README and the manual show in a shell block works as written.

A command in a ``sh``/``console`` block of README.md or docs/*.md is what a
user copies. Each one is parsed by the real click command tree exactly as
written (its options, their values and the panel's own options after the
command, as the panel group moves them), so a renamed or removed flag, a
wrong choice or a missing argument fails here. The ones that need no running
team, no network and no docker are also run as written, in a fresh working
directory; the rest are run as written by the end-to-end tests named in
``RUN_ELSEWHERE`` (which this test checks exist), or say why they cannot be
run on one machine (other hosts' addresses, a swarm node's paths).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import warnings
from pathlib import Path

import click
import pytest

from formation.cli import main

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_BLOCK = re.compile(r"^```(?:sh|console|bash|shell)\n(.*?)^```", re.S | re.M)
FORMATION = re.compile(r"^(?:\.venv/bin/)?formation\b")


def shown_commands() -> list[tuple[str, str]]:
    """(page, command) for every ``formation`` command in a shell block, ``&&`` chains split, ``$ `` prompts,
    trailing ``&`` and comments dropped, continuation lines joined."""
    out: list[tuple[str, str]] = []
    for page in PAGES:
        for block in SHELL_BLOCK.findall(page.read_text()):
            for line in block.replace("\\\n", " ").splitlines():
                line = line.strip().removeprefix("$ ")
                for part in line.split("&&"):
                    words = shlex.split(part, comments=True)
                    if words and words[-1] == "&":
                        words = words[:-1]
                    if words and FORMATION.match(words[0]):
                        out.append((page.relative_to(ROOT).as_posix(), shlex.join(["formation", *words[1:]])))
    return out


COMMANDS = shown_commands()

# Run as written here (no team, no network, no docker): each writes only into the working directory.
RUN_HERE = {
    "formation certs certs/ paper",
}

# Run as written (same words) by an end-to-end test, or not runnable on one machine, and why.
RUN_ELSEWHERE = {
    "formation image": "tests/test_docker.py (.ci/run builds the image with it)",
    "formation run --out runs/paper": "the README's first command; tests/test_runtime.py runs the paper in real time",
    "formation compose paper --swarm --out /srv/runs/paper --clock sim --robot point -o stack.yml":
        "writes /srv/runs/paper on the machine (a swarm node's path); tests/test_swarm.py deploys such a stack",
}


def _rest(ctx: click.Context) -> list[str]:
    """The words a group left for its command (click 8.2 deprecates ``protected_args``, 9 drops it)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return [*getattr(ctx, "protected_args", []), *ctx.args]


def _parse(words: list[str]) -> None:
    """Parse ``words`` (after ``formation``) through the click tree as the shell would hand them over."""
    ctx = main.make_context("formation", list(words))
    command: click.Command = main
    args = _rest(ctx)
    while isinstance(command, click.Group) and args:
        name, sub, rest = command.resolve_command(ctx, args)
        assert sub is not None, f"no command {name!r}"
        ctx = sub.make_context(name or "", rest, parent=ctx)
        command, args = sub, _rest(ctx)


def test_the_pages_show_commands() -> None:
    pages = {page for page, _ in COMMANDS}
    assert len(COMMANDS) >= 20 and {"docs/faults.md", "docs/security.md", "docs/sweeps.md"} <= pages, COMMANDS


@pytest.mark.parametrize(("page", "command"), COMMANDS, ids=[f"{p}: {c}" for p, c in COMMANDS])
def test_a_shown_command_parses_as_written(page: str, command: str, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    words = shlex.split(command)[1:]
    try:
        _parse(words)
    except click.BadParameter as exc:
        # A path the command wants to exist (a run directory, a copied record, a certificate folder) that this
        # empty directory lacks: the words themselves were understood.
        if "does not exist" not in str(exc):
            pytest.fail(f"{page}: `{command}`: {exc.format_message()}")
    except click.UsageError as exc:
        pytest.fail(f"{page}: `{command}`: {exc.format_message()}")


@pytest.mark.parametrize("command", sorted(RUN_HERE))
def test_a_shown_command_that_needs_no_team_runs_as_written(command: str, tmp_path: Path) -> None:
    assert command in {c for _, c in COMMANDS}, f"`{command}` is no longer shown: drop it from RUN_HERE"
    bin_dir = Path(sys.executable).parent
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    proc = subprocess.run(shlex.split(command), cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr


def test_every_command_said_to_run_elsewhere_is_still_shown_and_its_test_exists() -> None:
    shown = {c for _, c in COMMANDS}
    for command, where in RUN_ELSEWHERE.items():
        assert command in shown, f"`{command}` is no longer shown: drop it from RUN_ELSEWHERE"
        test_file = where.split()[0] if where.startswith("tests/") else re.search(r"tests/\S+\.py", where)
        path = test_file if isinstance(test_file, str) else (test_file.group(0) if test_file else None)
        assert path is None or (ROOT / path).is_file(), f"{where}: no such test file"
