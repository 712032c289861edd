"""Every ``formation`` command the README and the manual show in a shell block works as written.

A command in a ``sh``/``console`` block of README.md or docs/*.md is what a
user copies. Each one is parsed by the real click command tree exactly as
written (its options, their values and the panel's own options after the
command, as the panel group moves them), so a renamed or removed flag, a
wrong choice or a missing argument fails here. The ones that need no running
team, no network and no docker are also run as written, in a fresh working
directory; the manual's panel sessions (and the README's first command) are
typed as written against a real run by ``tests/test_docs_sessions.py``; every
other one names the test that runs it with this machine's addresses or its own
names, and why not as written (other hosts' addresses, a swarm node's paths,
a sweep of minutes). A command shown nowhere in these lists fails the test.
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
    "formation check dense",
}

# Pages whose every command tests/test_docs_sessions.py types as written against a real run (the README's first
# command is that run in the fault panel's session).
SESSION_PAGES = {"docs/faults.md", "docs/fdi.md"}
SESSION_COMMANDS = {"formation run --out runs/paper"}

# The rest: where the same command runs (with this machine's addresses or a test's own names), and why not as
# written here.
RUN_ELSEWHERE = {
    "formation sweep ring5-lie.toml --resilience blocklist --seeds 1-3 --set "
    "'robot_faults[0].offset=[0.01,0.0],[0.03,0.0],[0.1,0.0],[0.3,0.0]' --set "
    "'robot_faults[0].blocks=[3],[5],\"all\"' --out runs/sweep-lie":
        "tests/test_blocklist.py: the same sweep of the same scenario, one seed, two sizes and two blocks",
    "formation image": "tests/test_docker.py: .ci/run builds the image with it before the container tests",
    "formation panel --backend docker --project w19bench isolate 3":
        "tests/test_docker.py: the same on its own compose project (w19bench is the benchmark's)",
    "formation panel --backend docker --project w19bench heal":
        "tests/test_docker.py: the same on its own compose project (w19bench is the benchmark's)",
    "formation run paper --spawn none --listen tcp/0.0.0.0:7447 --out runs/two-hosts":
        "tests/test_multihost.py: two hosts' commands on loopback endpoints (A and B are other machines)",
    "formation world --connect tcp/A:7447 --listen tcp/0.0.0.0:7448":
        "tests/test_multihost.py: two hosts' commands on loopback endpoints (A and B are other machines)",
    "formation merge runs/two-hosts agent-4.mcap":
        "tests/test_multihost.py: a record copied from the other host, merged (tests/test_records.py too)",
    "formation compose paper --swarm --out /srv/runs/paper --clock sim --robot point -o stack.yml":
        "tests/test_swarm.py: deploys such a stack (this one writes /srv/runs/paper, a swarm node's path)",
    "formation panel --backend docker --project paper --connect tcp/127.0.0.1:7447 isolate 3":
        "tests/test_swarm.py: the docker panel on a swarm node, against the stack it deployed",
    "formation run paper --secure certs/ --out runs/secure":
        "tests/test_security.py: the page's example with the test's own certificates and namespace",
    "formation panel --secure certs/ drop 1 2":
        "tests/test_security.py: the page's example with the test's own certificates and namespace",
    "formation sweep paper --out runs/ko --seeds 1-20 --set gains.ko=0.4,0.6,0.8 --set noise.position_std=0.01,0.02":
        "tests/test_sweep.py: the same flags on a small grid (these 120 cases take minutes)",
    "formation sweep --report runs/ko": "tests/test_sweep.py: --report on the sweep it ran",
    "formation sim dense --resilience off --out runs/dense-off":
        "benchmarks/bench_resilience.py: the dense scenario with resilience off, lies and not (a minute of sim)",
}
# The hosts' robots: one entry for all five (their words differ only in ids and ports).
AGENT_ON_HOSTS = re.compile(r"^formation agent --id [1-5] (--connect tcp/[AB]:\d+ )+--listen tcp/0\.0\.0\.0:\d+$")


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


def test_every_shown_command_is_run_somewhere() -> None:
    unaccounted = [(page, c) for page, c in COMMANDS
                   if c not in RUN_HERE and c not in RUN_ELSEWHERE and c not in SESSION_COMMANDS
                   and page not in SESSION_PAGES and not AGENT_ON_HOSTS.match(c)]
    assert not unaccounted, f"say where these run as written (RUN_HERE, RUN_ELSEWHERE): {unaccounted}"


def test_every_command_said_to_run_elsewhere_is_still_shown_and_its_test_exists() -> None:
    shown = {c for _, c in COMMANDS}
    for command, where in RUN_ELSEWHERE.items():
        assert command in shown, f"`{command}` is no longer shown: drop it from RUN_ELSEWHERE"
        assert (ROOT / where.split(":")[0]).is_file(), f"{where}: no such test file"
    assert SESSION_COMMANDS <= shown and SESSION_PAGES <= {page for page, _ in COMMANDS}
