"""The README, CHANGELOG.md and docs/ stay true: their numbers come from the commands they show, their paths exist.

A fresh clone must hold everything the README, docs/ and the code's
docstrings point to, and nothing may point outside the repository. The
paper's results table lives on docs/scenarios.md.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from experiment.scenario import load
from formation.sim.simulator import run

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", ROOT / "CHANGELOG.md", ROOT / "benchmarks" / "README.md",
        *sorted((ROOT / "docs").glob("*.md"))]
SCENARIOS_PAGE = ROOT / "docs" / "scenarios.md"
CODE = [p for pkg in ("agents", "world", "topology", "experiment", "bus", "formation", "benchmarks", "tests")
        for p in sorted((ROOT / pkg).rglob("*.py"))]

# A repo path: a known top-level entry, then path characters, ending in a file extension or a slash.
TOP = r"(?:agents|world|topology|experiment|bus|formation|benchmarks|tests|docs|\.ci)"
PATH_RE = re.compile(rf"(?<![\w./-])({TOP}/[\w./-]*[\w/])")


def _row(readme: str, command: str) -> list[str]:
    for line in readme.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == f"`{command}`":
            return cells
    raise AssertionError(f"docs/scenarios.md has no table row for `{command}`")


def _mm(cell: str) -> float:
    value, unit = cell.split()
    assert unit == "mm", cell
    return float(value) / 1e3


@pytest.mark.parametrize(("command", "centralized"), [("formation sim --out runs/sim", False),
                                                      ("formation sim --centralized --out runs/central", True)])
def test_the_scenarios_page_sim_rows_are_what_the_commands_print(command: str, centralized: bool) -> None:
    cells = _row(SCENARIOS_PAGE.read_text(), command)
    _, summ = run(load("paper"), centralized=centralized)
    final = summ["final"]
    for cell, name in zip(cells[1:4], ("estimation_error", "centroid_error", "formation_error"), strict=True):
        # the page gives three significant digits, as `formation sim` prints them
        assert float(f"{final[name]:.3g}") == pytest.approx(_mm(cell)), (name, cell, final[name])
    settled = [None if v == "never" else float(v) for v in cells[4].removesuffix(" s").split(" / ")]
    assert settled == [summ["settling_time"][k] for k in ("estimation", "centroid", "formation")], cells[4]


def test_nothing_points_outside_the_repository() -> None:
    for path in DOCS + CODE:
        text = path.read_text()
        for bad in ("../shared", "EQUATIONS.md", "ZENOH.md", "STYLE.md", "TOOLS-FIELD.md"):
            if path.name == "test_readme.py":
                continue
            assert bad not in text, f"{path.relative_to(ROOT)} points to {bad}, which is not in the repository"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_path_a_document_names_exists(doc: Path) -> None:
    text = doc.read_text()
    missing = set()
    for match in PATH_RE.finditer(text):
        name = match.group(1).rstrip(".")
        if "*" in name or "<" in name or not Path(name).suffix and not name.endswith("/"):
            # a bare word after a package name ("agents/ maths") or a pattern is not a path
            if not (ROOT / name).exists() and Path(name).suffix:
                missing.add(name)
            continue
        if not (ROOT / name).exists():
            missing.add(name)
    assert not missing, f"{doc.relative_to(ROOT)} names paths that do not exist: {sorted(missing)}"
    for link in re.findall(r"\]\(([^)#]+)\)", text):
        if "://" not in link:
            assert (doc.parent / link).exists(), f"{doc.relative_to(ROOT)}: broken link {link}"
