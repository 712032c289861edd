"""``formation sweep``: a scenario over seeds and parameter values, on a process pool or a Dask cluster.

Floor 5 (the application). A sweep is the cartesian product of ``--set KEY=V1,V2,...``
values (any scenario key by its dotted path, ``faults[0].p`` for an entry of
an array of tables) times ``--seeds``. Each case is a scenario document,
validated as a scenario file is, and runs the reference simulator (``sim``)
or a lockstep run of the runtime's processes (``lockstep``, point robots).
Cases run on a local process pool (``--jobs``) or, with ``--scheduler
tcp://HOST:8786``, on a Dask distributed cluster (the optional extra
``pip install -e '.[sweep]'``; every worker needs this package installed).

Outputs in ``DIR``: ``sweep.json`` (the grid, the scenario's text and sha256,
the versions), ``cases/<id>.json`` (one per finished case, written as it
finishes: a rerun with the same ``DIR`` and arguments skips them, so an
interrupted sweep resumes), ``sweep.csv`` (one row per case, in grid order:
the swept keys as given, ``seed``, then the summary flattened with dots, e.g.
``final.estimation_error``) and ``sweep.png`` (box plots of the metrics
against each swept key). :func:`report` prints median, p10 and p90 per value.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import json
import math
import os
import platform
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from experiment.scenario import ScenarioError, dumps, parse, read_text, with_resilience_mode
from formation.results.rundir import atomic_file, write_json

__all__ = ["Case", "SweepError", "SweepResult", "build_figure", "expand", "parse_seeds", "parse_set", "report",
           "run_case", "sweep", "unit"]

CLOCKS = ("sim", "lockstep")
#: The metrics sweep.png and the report show, when present (flattened summary columns).
KEY_METRICS = ("final.estimation_error", "final.centroid_error", "final.formation_error")


class SweepError(ValueError):
    """A sweep's arguments or directory cannot be used: names the key, the value or the file."""


# ---------------------------------------------------------------------------- the grid


@dataclass(frozen=True)
class SetSpec:
    """One ``--set KEY=V1,V2,...``: a dotted path into the scenario document and its values."""

    key: str
    values: tuple[Any, ...]


def _split_values(text: str) -> list[str]:
    """``"0.5,[1, 2],x"`` -> ``["0.5", "[1, 2]", "x"]``: commas inside brackets or quotes stay."""
    out, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
            cur.append(ch)
        elif ch == "[":
            depth += 1
            cur.append(ch)
        elif ch == "]":
            depth -= 1
            cur.append(ch)
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    out.append("".join(cur))
    return [v.strip() for v in out]


def _value(text: str) -> Any:
    """A TOML value (``0.5``, ``true``, ``[0.1, 0.0]``, ``"drop"``); a bare word is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(text: str) -> SetSpec:
    """``--set KEY=V1,V2,...``.

    Raises
    ------
    SweepError
        Without ``=``, an empty key, or no value.
    """
    key, eq, values = text.partition("=")
    key = key.strip()
    if not eq or not key:
        raise SweepError(f"--set {text!r}: expected KEY=V1,V2,... (e.g. gains.ko=0.4,0.6)")
    parts = [v for v in _split_values(values) if v]
    if not parts:
        raise SweepError(f"--set {key}: no value given")
    return SetSpec(key, tuple(_value(v) for v in parts))


def parse_seeds(text: str | None, default: int) -> list[int]:
    """``"1-50"``, ``"1,3,7"``, ``"4"`` (integers >= 0), or None: the scenario's own seed."""
    if text is None:
        return [default]
    seeds: list[int] = []
    for part in text.split(","):
        lo, dash, hi = part.strip().partition("-")
        try:
            a = int(lo)
            b = int(hi) if dash else a
        except ValueError:
            raise SweepError(f"--seeds {text!r}: expected A-B, A,B,C or A (integers >= 0)") from None
        if a < 0 or b < a:
            raise SweepError(f"--seeds {text!r}: {part.strip()!r} is not a range of integers >= 0")
        seeds += list(range(a, b + 1))
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"--seeds {text!r}: a seed is given twice")
    return seeds


_PATH_STEP = Any  # a str key or an int index


def _path(key: str) -> list[_PATH_STEP]:
    """``"faults[0].p"`` -> ``["faults", 0, "p"]``."""
    out: list[_PATH_STEP] = []
    for chunk in key.split("."):
        name, _, rest = chunk.partition("[")
        if not name:
            raise SweepError(f"--set {key}: empty name in the path")
        out.append(name)
        while rest:
            index, close, rest = rest.partition("]")
            if not close or not index.isdigit():
                raise SweepError(f"--set {key}: bad index [{index}")
            out.append(int(index))
            rest = rest[1:] if rest.startswith("[") else rest
            if rest:
                raise SweepError(f"--set {key}: unexpected {rest!r} after an index")
    return out


def apply_set(doc: dict[str, Any], key: str, value: Any) -> None:
    """Set ``doc``'s ``key`` (a dotted path) to ``value``; the key's table or array entry must exist.

    A new key of an existing table is allowed (the scenario's validation then
    refuses it if it is not one), so optional keys can be swept.
    """
    steps = _path(key)
    node: Any = doc
    for pos, step in enumerate(steps[:-1]):
        if isinstance(step, int):
            if not isinstance(node, list) or step >= len(node):
                where = ".".join(str(s) for s in steps[:pos])
                raise SweepError(f"--set {key}: {where!r} has no entry [{step}]")
            node = node[step]
        else:
            if not isinstance(node, dict) or step not in node:
                raise SweepError(f"--set {key}: the scenario has no table {step!r}")
            node = node[step]
    last = steps[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node):
            raise SweepError(f"--set {key}: no entry [{last}]")
        node[last] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise SweepError(f"--set {key}: {'.'.join(str(s) for s in steps[:-1])!r} is not a table")


@dataclass(frozen=True)
class Case:
    """One case: its id (a digest of what it sets), the swept values, the seed and the scenario document."""

    id: str
    params: tuple[tuple[str, Any], ...]
    seed: int
    doc: dict[str, Any] = field(hash=False, compare=False)

    def label(self) -> str:
        return ", ".join([*(f"{k}={v!r}" for k, v in self.params), f"seed={self.seed}"])


def expand(base: dict[str, Any], sets: Sequence[SetSpec], seeds: Sequence[int], source: str) -> list[Case]:
    """Every case of the grid, each validated as a scenario (the first bad one fails with its key named)."""
    combos: list[tuple[tuple[str, Any], ...]] = [()]
    for spec in sets:
        combos = [c + ((spec.key, v),) for c in combos for v in spec.values]
    keys = [s.key for s in sets]
    if len(set(keys)) != len(keys):
        raise SweepError(f"--set: a key is given twice ({', '.join(sorted(k for k in keys if keys.count(k) > 1))})")
    cases = []
    for params in combos:
        for seed in seeds:
            doc = copy.deepcopy(base)
            for key, value in params:
                apply_set(doc, key, value)
            doc["seed"] = seed
            try:
                parse(doc, f"{source} with {', '.join(f'{k}={v!r}' for k, v in params) or 'no change'}")
            except ScenarioError as exc:
                raise SweepError(str(exc)) from None
            digest = hashlib.sha256(json.dumps([list(params), seed], sort_keys=True, default=str).encode())
            cases.append(Case(digest.hexdigest()[:16], params, seed, doc))
    return cases


# ---------------------------------------------------------------------------- one case


def flatten(doc: Any, prefix: str = "") -> dict[str, Any]:
    """A summary as columns: ``final.estimation_error``, ``windows[0].recovery_s``, ... (lists of scalars as counts)."""
    out: dict[str, Any] = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    name = prefix[:-1]
    if isinstance(doc, list):
        if all(isinstance(v, dict) for v in doc) and doc:
            for i, v in enumerate(doc):
                out.update(flatten(v, f"{name}[{i}]."))
        elif not doc or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in doc):
            out[name + ".count"] = len(doc)  # e.g. fdi.isolations: how many
        else:
            out[name] = json.dumps(doc)
        return out
    out[name] = doc
    return out


#: Summary entries left out of a sweep's row: the same in every case, or the run's own timing.
_NOT_IN_ROW = ("scenario", "n_agents", "dim", "duration", "dt", "tolerance", "lambda_m", "ko_bound", "wall_time",
               "partial")


def _row_of(summary: dict[str, Any]) -> dict[str, Any]:
    doc = {k: v for k, v in summary.items() if k not in _NOT_IN_ROW}
    fdi = doc.get("fdi")
    if isinstance(fdi, dict):  # detection delays: per fault, the first, median and last observer, and who missed
        for d in fdi.get("detection_delay_s", []):
            values = sorted(v for v in d.get("delays", {}).values() if v is not None)
            d["first"] = values[0] if values else None
            d["median"] = values[len(values) // 2] if values else None
            d["last"] = values[-1] if values else None
            d["missed"] = sum(1 for v in d.get("delays", {}).values() if v is None)
            d.pop("delays", None)
    return flatten(doc)


def run_case(case: dict[str, Any]) -> dict[str, Any]:
    """Run one case (a plain dict: picklable for a pool or a Dask worker); returns its row.

    Keys of ``case``: ``id``, ``params`` [[key, value], ...], ``seed``, ``doc``,
    ``clock``, ``source``, ``dir`` (for lockstep runs). A case that fails is
    a row with ``status`` ``"error"`` and the error, never an exception.
    """
    row: dict[str, Any] = {"case": case["id"], **{k: v for k, v in case["params"]}, "seed": case["seed"]}
    start = time.perf_counter()
    try:
        if case["clock"] == "sim":
            from formation.sim.simulator import run_fdi

            _, summary, _ = run_fdi(parse(case["doc"], case["source"]))
        else:
            summary = _lockstep(case)
        row.update(status="ok", error="")
        row.update(_row_of(summary))
    except Exception as exc:  # noqa: BLE001 - a failed case is recorded, the sweep goes on
        row.update(status="error", error=f"{type(exc).__name__}: {exc}"[:500])
    row["wall_time"] = round(time.perf_counter() - start, 3)
    return row


def _lockstep(case: dict[str, Any]) -> dict[str, Any]:
    """A lockstep run of point robots (``formation run --clock sim``) of the case, in ``dir/cases/<id>/``."""
    root = Path(case["dir"]) / "cases"
    spec = root / f"{case['id']}.toml"
    spec.write_text(dumps(case["doc"]))
    out = root / case["id"]
    args = [sys.executable, "-m", "formation", "run", str(spec), "--clock", "sim", "--robot", "point",
            "--no-figures", "--out", str(out), "--namespace", f"sweep{os.getpid()}x{case['id']}"]
    done = subprocess.run(args, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=3600)
    if done.returncode != 0:
        tail = [line for line in done.stderr.splitlines() if line.strip()]
        raise RuntimeError(f"formation run exited with {done.returncode}: {tail[-1] if tail else ''}")
    return json.loads((out / "summary.json").read_text())


# ---------------------------------------------------------------------------- engines


class _Pool:
    """A local process pool (spawned, never forked: the parent may hold Zenoh or matplotlib state)."""

    def __init__(self, jobs: int) -> None:
        import concurrent.futures
        import multiprocessing

        self._cf = concurrent.futures
        self.pool = concurrent.futures.ProcessPoolExecutor(max_workers=jobs,
                                                           mp_context=multiprocessing.get_context("spawn"))
        self.name = f"a local process pool of {jobs}"

    def run(self, cases: list[dict[str, Any]]) -> Iterable[dict[str, Any]]:
        futures = [self.pool.submit(run_case, c) for c in cases]
        try:
            for f in self._cf.as_completed(futures):
                yield f.result()
        finally:
            for f in futures:
                f.cancel()

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)


class _Dask:
    """A Dask distributed cluster at ``address`` (``tcp://HOST:8786``)."""

    def __init__(self, address: str) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise SweepError("--scheduler needs Dask: pip install -e '.[sweep]'") from None
        try:
            self.client = Client(address, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"--scheduler {address}: no Dask scheduler answers ({exc})") from None
        workers = len(self.client.scheduler_info().get("workers", {}))
        self.name = f"the Dask cluster at {address} ({workers} workers)"

    def run(self, cases: list[dict[str, Any]]) -> Iterable[dict[str, Any]]:
        from distributed import as_completed

        futures = [self.client.submit(run_case, c, key=f"case-{c['id']}", pure=False) for c in cases]
        try:
            for f in as_completed(futures):
                yield f.result()
        finally:
            self.client.cancel(futures)

    def close(self) -> None:
        self.client.close()


# ---------------------------------------------------------------------------- the sweep


@dataclass
class SweepResult:
    """What a sweep did: the grid, how many cases ran now and were taken from an earlier run, the rows."""

    out: Path
    cases: list[Case]
    ran: int
    resumed: int
    rows: list[dict[str, Any]]
    engine: str

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("status") != "ok"]


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("zenoh-formation", "numpy", "eclipse-zenoh", "dask", "distributed"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    return out


def _grid_doc(spec: str, text: str, sets: Sequence[SetSpec], seeds: Sequence[int], clock: str) -> dict[str, Any]:
    return {"scenario": spec, "sha256": hashlib.sha256(text.encode()).hexdigest(), "clock": clock,
            "set": [{"key": s.key, "values": list(s.values)} for s in sets], "seeds": list(seeds)}


def sweep(spec: str, out: Path, sets: Sequence[SetSpec], seeds: Sequence[int] | None = None, *, clock: str = "sim",
          jobs: int = 1, scheduler: str | None = None, figures: bool = True,
          progress: Callable[[int, int], None] | None = None, resilience: str | None = None) -> SweepResult:
    """Run every case of the grid not already in ``out`` (module docstring).

    ``resilience`` (``--resilience``): every case with ``[resilience] mode`` set to it, or ``"off"``
    without its ``[resilience]`` (:func:`experiment.scenario.with_resilience_mode`); the grid records it.

    ``progress(done, total)`` is called as cases finish. On Ctrl-C the cases
    that finished stay written (``cases/*.json``, ``sweep.csv``) and the
    exception goes on.

    Raises
    ------
    SweepError
        On a bad key or value (naming it), an unknown clock, or an ``out`` that
        holds another sweep.
    """
    if clock not in CLOCKS:
        raise SweepError(f"--clock must be one of {', '.join(CLOCKS)}; got {clock!r}")
    try:
        text, source = read_text(spec)
        base = tomllib.loads(text)
        if resilience is not None:
            base = with_resilience_mode(base, resilience)
    except (ScenarioError, tomllib.TOMLDecodeError) as exc:
        raise SweepError(str(exc)) from None
    seeds = list(seeds) if seeds is not None else [int(base.get("seed", 0))]
    cases = expand(base, sets, seeds, source)
    grid = _grid_doc(spec, text, sets, seeds, clock)
    if resilience is not None:  # only when given: a sweep directory of before resumes as it was
        grid["resilience"] = resilience
    out = Path(out)
    _prepare(out, grid, text)
    done_rows = {c.id: row for c in cases if (row := _read_case(out, c.id)) is not None}
    pending = [c for c in cases if c.id not in done_rows]
    engine = _Dask(scheduler) if scheduler is not None else _Pool(max(1, min(jobs, len(pending) or 1)))
    ran = 0
    try:
        if progress is not None:
            progress(len(done_rows), len(cases))
        payload = [{"id": c.id, "params": [list(p) for p in c.params], "seed": c.seed, "doc": c.doc,
                    "clock": clock, "source": source, "dir": str(out)} for c in pending]
        for row in engine.run(payload) if payload else ():
            _write_json(out / "cases" / f"{row['case']}.json", row)
            done_rows[row["case"]] = row
            ran += 1
            if progress is not None:
                progress(len(done_rows), len(cases))
    finally:
        engine.close()
        rows = [done_rows[c.id] for c in cases if c.id in done_rows]
        write_csv(out / "sweep.csv", rows, [s.key for s in sets])
    if figures and rows:
        draw(out / "sweep.png", rows, [s.key for s in sets], Path(spec).stem if spec.endswith(".toml") else spec)
    return SweepResult(out, cases, ran, len(cases) - len(pending), rows, engine.name)


def _prepare(out: Path, grid: dict[str, Any], text: str) -> None:
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out} is a file, not a directory")
    known = {"sweep.json", "sweep.csv", "sweep.png", "cases", "sweep.csv.tmp", "sweep.json.tmp"}
    if out.is_dir() and any(out.iterdir()):
        foreign = sorted(p.name for p in out.iterdir() if p.name not in known)
        if foreign:
            raise SweepError(f"{out} holds files that formation sweep did not write ({', '.join(foreign[:5])}); "
                             "give a new or empty --out directory")
        try:
            old = json.loads((out / "sweep.json").read_text())
        except (OSError, ValueError):
            old = None
        if old is not None and {k: old.get(k) for k in grid} != grid:
            raise SweepError(f"{out} holds another sweep (its sweep.json differs in "
                             f"{', '.join(k for k in grid if old.get(k) != grid[k])}): give the same arguments "
                             "to resume it, or a new --out")
    (out / "cases").mkdir(parents=True, exist_ok=True)
    _write_json(out / "sweep.json", {**grid, "text": text, "versions": _versions()})


def _read_case(out: Path, case_id: str) -> dict[str, Any] | None:
    try:
        row = json.loads((out / "cases" / f"{case_id}.json").read_text())
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) and row.get("case") == case_id else None


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    write_json(path, doc, indent=1, default=str)  # a sweep's files as they always were: indent 1, str() for the rest


def columns(rows: Sequence[dict[str, Any]], swept: Sequence[str]) -> list[str]:
    """The CSV's columns: the swept keys as given, ``seed``, the summary's in first-seen order, then the rest."""
    head = [*swept, "seed"]
    seen: list[str] = []
    for row in rows:
        for k in row:
            if k not in head and k not in seen and k not in ("case", "status", "error", "wall_time"):
                seen.append(k)
    return [*head, *seen, "status", "error", "wall_time", "case"]


def write_csv(path: Path, rows: Sequence[dict[str, Any]], swept: Sequence[str]) -> None:
    cols = columns(rows, swept)
    with atomic_file(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in cols})


def read_csv(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="") as fh:
            return list(csv.DictReader(fh))
    except OSError as exc:
        raise SweepError(f"{path}: cannot read it: {exc.strerror or exc}") from None


def _metrics(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The metrics to show: the final errors, and per fault window its recovery and the first detection delay."""
    names = list(KEY_METRICS)
    for row in rows:
        for k in row:
            if (k.endswith(".recovery_s") or k.endswith(".first")) and k not in names:
                names.append(k)
    return [m for m in names if any(_number(r.get(m)) is not None for r in rows)][:6]


def _number(v: Any) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def unit(metric: str) -> str:
    """The unit of a metric column: m for an error, s for a time (a recovery, a detection delay), else ""."""
    if metric.endswith("_error"):
        return "m"
    if metric.endswith("_s") or metric.endswith(".first") or ".detection_delay_s" in metric:
        return "s"
    return ""


def _with_unit(metric: str) -> str:
    return f"{metric} [{unit(metric)}]" if unit(metric) else metric


#: Type sizes of sweep.png [pt]: tick labels readable when the PNG is shown at its size.
TICK_PT, LABEL_PT, TITLE_PT = 9, 10, 11


def draw(path: Path, rows: Sequence[dict[str, Any]], swept: Sequence[str], scenario: str | None = None) -> Path:
    """``sweep.png``: a box plot of each metric against each swept key (against the seed when none is swept)."""
    fig = build_figure(rows, swept, scenario)
    fig.savefig(path, dpi=100)
    return path


def build_figure(rows: Sequence[dict[str, Any]], swept: Sequence[str], scenario: str | None = None) -> Any:
    """The figure of :func:`draw`, titled with the scenario's name and what was swept."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    keys = list(swept) or ["seed"]
    metrics = _metrics(rows)
    if not metrics:
        metrics = list(KEY_METRICS)
    fig = Figure(figsize=(3.4 * len(metrics), 2.8 * len(keys) + 0.6), layout="constrained")
    axes = fig.subplots(len(keys), len(metrics), squeeze=False)
    for r, key in enumerate(keys):
        values = sorted({str(row.get(key)) for row in rows}, key=_sort_key)
        for c, metric in enumerate(metrics):
            ax = axes[r][c]
            data = [[x for row in rows if str(row.get(key)) == v and (x := _number(row.get(metric))) is not None]
                    for v in values]
            if key == "seed" and not swept:
                ax.plot(range(1, len(values) + 1), [d[0] if d else float("nan") for d in data], "o")
            else:
                ax.boxplot([d if d else [float("nan")] for d in data])
            ax.set_xticks(range(1, len(values) + 1), values, rotation=30)
            ax.tick_params(labelsize=TICK_PT)
            ax.set_xlabel(key, fontsize=LABEL_PT)
            ax.set_ylabel(_with_unit(metric), fontsize=LABEL_PT)
            flat = [x for d in data for x in d]
            if flat and min(flat) > 0 and max(flat) / min(flat) > 20:
                ax.set_yscale("log")
            ax.grid(True, alpha=0.3)
    seeds = len({str(row.get("seed")) for row in rows})
    what = " x ".join(swept) if swept else "seeds"
    fig.suptitle(f"sweep of {scenario or 'the scenario'}: {what}"
                 + (f" ({seeds} seed{'s' if seeds != 1 else ''} each)" if swept else "")
                 + f", {len(rows)} cases; boxes: median, quartiles, whiskers 1.5 IQR", fontsize=TITLE_PT)
    return fig


def _sort_key(v: str) -> tuple[int, float | str]:
    x = _number(v)
    return (0, x) if x is not None else (1, v)


def report(out: Path) -> str:
    """``formation sweep --report DIR``: per swept key and value, median (p10, p90) of each metric, in Markdown."""
    try:
        grid = json.loads((Path(out) / "sweep.json").read_text())
    except (OSError, ValueError):
        raise SweepError(f"{out}: no sweep.json (is it a formation sweep directory?)") from None
    rows = read_csv(Path(out) / "sweep.csv")
    swept = [s["key"] for s in grid.get("set", [])] or ["seed"]
    ok = [r for r in rows if r.get("status") == "ok"]
    metrics = _metrics(ok)
    lines = [f"# Sweep of {grid.get('scenario')} ({len(rows)} cases, {len(ok)} ok, clock {grid.get('clock')})", "",
             "Each cell: the median (p10, p90) of the metric over the cases with that value; errors in m, "
             "times in s.", ""]
    for key in swept:
        values = sorted({r.get(key, "") for r in ok}, key=_sort_key)
        lines += [f"## {key}", "", "| " + " | ".join([key, "cases", *map(_with_unit, metrics)]) + " |",
                  "|" + "---|" * (len(metrics) + 2)]
        for v in values:
            sel = [r for r in ok if r.get(key) == v]
            cells = [v, str(len(sel))]
            for m in metrics:
                xs = sorted(x for r in sel if (x := _number(r.get(m))) is not None)
                cells.append(_quantiles(xs))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    failed = [r for r in rows if r.get("status") != "ok"]
    if failed:
        lines += [f"{len(failed)} case(s) failed:", *(f"- {r.get('case')}: {r.get('error')}" for r in failed[:10]), ""]
    return "\n".join(lines)


def _quantiles(xs: list[float]) -> str:
    if not xs:
        return "-"

    def q(p: float) -> float:
        pos = p * (len(xs) - 1)
        lo, hi = int(math.floor(pos)), int(math.ceil(pos))
        return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)

    return f"{q(0.5):.3g} ({q(0.1):.3g}, {q(0.9):.3g})"
