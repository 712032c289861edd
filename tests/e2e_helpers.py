"""Shared helpers for end-to-end tests that run the real CLI as OS processes.

Nothing here is a test. The pieces:

* scenarios: :func:`scenario_doc` (a small valid document) and
  :func:`noiseless_doc` (the same without its ``[noise]`` table), :func:`to_toml`,
  :func:`write_scenario`; :func:`paper_with` (the paper's experiment with other
  tables, for the unit tests of the simulator);
* processes: :func:`start_formation` runs ``python -m formation ...`` in its own
  process group with stdout/stderr in files (no pipe to fill up), returning a
  :class:`FormationProcess`; :func:`run_cli` runs a short command to completion,
  :func:`run_panel` a ``formation panel`` command against a run; :func:`unique_ns`
  names a run's namespace (runs of parallel tests never share one);
* results: :func:`read_json`, :func:`read_status` (``status.json`` or
  ``run.json["status"]``), :func:`rejections`, :func:`reference_trace`;
* ``/proc`` without psutil: :func:`proc_stat`, :func:`descendants`,
  :func:`cmdline`, :func:`processes_with_arg`, :func:`still_running`,
  :func:`kill_tree`;
* Zenoh: :func:`listening_peer` (a peer of our own that a run dials),
  :func:`alive_keys` (the liveliness tokens of a run's world and robots) and
  :func:`wait_for_tokens` (with a :class:`bus.liveliness.TokenWatch`),
  :class:`TickWatch` (the newest tick of the run's world);
* :func:`wait_until`: poll a condition with a deadline (never a bare sleep).
"""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from bus import keys, wire
from bus.liveliness import TokenWatch
from bus.net import NetOptions, free_tcp_port, local_endpoint, open_session
from bus.procstat import ProcStat, all_processes, cmdline, proc_stat
from experiment.scenario import Scenario, dumps, load, parse
from formation.sim.simulator import Trace
from formation.sim.simulator import run as simulate_run

# --------------------------------------------------------------------------- scenarios

SMALL_SCENARIO: dict[str, Any] = {
    "name": "small",
    "n_agents": 4,
    "dim": 2,
    "duration": 5.0,
    "dt": 0.05,
    "seed": 3,
    "gains": {"ko": 1.0, "k1c": 0.5, "k2c": 0.8},
    "topology": {"edges": [[1, 2], [2, 3], [3, 4], [4, 1]]},
    "centroid": {"kind": "static", "point": [1.0, 1.0]},
    "formation": {"kind": "circle", "radius": 0.5},
    "initial": {"positions": [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]},
    "noise": {"position_std": 0.01},
    "world": {"robot": "point"},
}


def scenario_doc(**overrides: Any) -> dict[str, Any]:
    """A small valid scenario: 4 point robots on a ring, 5 s at dt = 0.05, 1 cm noise.

    Top-level keys in `overrides` replace the defaults (a table replaces the
    whole table).
    """
    doc = json.loads(json.dumps(SMALL_SCENARIO))  # deep copy
    doc.update(json.loads(json.dumps(overrides)))
    return doc


_NOISELESS: dict[str, Any] = {k: v for k, v in SMALL_SCENARIO.items() if k != "noise"}


def noiseless_doc(**overrides: Any) -> dict[str, Any]:
    """:func:`scenario_doc` without its ``[noise]`` table (the parser's default: no noise); what the
    tests of the scenario parser mutate."""
    doc = copy.deepcopy(_NOISELESS)
    doc.update(copy.deepcopy(overrides))
    return doc


def paper_with(action: str | None = None, actuator: list[dict[str, Any]] | None = None,
               **doc_overrides: Any) -> Scenario:
    """The paper's experiment with ``actuator`` faults, its [fdi] table's action set (None: FDI off).

    Top-level keys in `doc_overrides` replace the paper's (a table replaces the
    whole table).
    """
    doc = copy.deepcopy(load("paper").raw)
    doc.update(copy.deepcopy(doc_overrides))
    if actuator is not None:
        doc["actuator_faults"] = actuator
    if action is None:
        doc.pop("fdi", None)
    else:
        doc.setdefault("fdi", {})["action"] = action
    return parse(doc, "<test>")


to_toml = dumps


def write_scenario(path: Path, doc: Mapping[str, Any] | None = None, **overrides: Any) -> Path:
    """Write `doc` (default :func:`scenario_doc` ``(**overrides)``) to `path`.

    `path` may be a directory: the file is then ``path / "scenario.toml"``.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "scenario.toml"
    if doc is None:
        doc = scenario_doc(**overrides)
    elif overrides:
        raise TypeError("give either doc or overrides")
    path.write_text(to_toml(doc))
    return path


# --------------------------------------------------------------------------- processes

FORMATION = (sys.executable, "-m", "formation")


@dataclass
class FormationProcess:
    """A ``formation`` command running in its own process group (see :func:`start_formation`)."""

    proc: subprocess.Popen[bytes]
    args: list[str]
    stdout_path: Path
    stderr_path: Path
    seen: dict[int, ProcStat] = field(default_factory=dict)  # every descendant ever listed

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def wait(self, timeout: float) -> int:
        """Exit code; raises :class:`subprocess.TimeoutExpired` with the stderr tail on timeout."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired as exc:
            exc.stderr = self.stderr().encode()[-4000:]
            raise

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def descendants(self) -> list[ProcStat]:
        """The live descendants now; remembered in :attr:`seen` for :meth:`cleanup`."""
        found = descendants(self.pid)
        for p in found:
            self.seen[p.pid] = p
        return found

    def describe(self) -> str:
        return (f"{' '.join(self.args)}\nexit code {self.proc.returncode}\n"
                f"--- stdout\n{self.stdout()[-3000:]}\n--- stderr\n{self.stderr()[-6000:]}")

    def cleanup(self) -> None:
        """SIGKILL the process and every descendant still running (by pid), then reap it."""
        if self.proc.poll() is None:
            self.descendants()
        kill_tree(self.pid, extra=self.seen.values())
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass


def start_formation(args: Sequence[str], log_dir: Path, *, name: str = "formation",
                    env: Mapping[str, str] | None = None) -> FormationProcess:
    """Start ``python -m formation ARGS`` with ``start_new_session=True``.

    Its stdout and stderr go to ``log_dir/<name>.stdout`` / ``.stderr``. The
    returned process's pid is the orchestrator's own (no shell in between).
    Call :meth:`FormationProcess.cleanup` when done (e.g. in a fixture).
    """
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    out_path, err_path = log_dir / f"{name}.stdout", log_dir / f"{name}.stderr"
    full = [*FORMATION, *map(str, args)]
    environ = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        proc = subprocess.Popen(full, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                env=environ, start_new_session=True)
    return FormationProcess(proc, full, out_path, err_path)


def run_cli(args: Sequence[str], *, timeout: float = 60.0, cwd: Path | None = None
            ) -> subprocess.CompletedProcess[str]:
    """Run ``python -m formation ARGS`` to completion; text stdout and stderr captured."""
    return subprocess.run([*FORMATION, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, stdin=subprocess.DEVNULL, start_new_session=True)


def run_panel(out: Path, *args: object, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """``formation panel --run OUT ARGS`` to completion (see :func:`run_cli`)."""
    return run_cli(["panel", "--run", out, *args], timeout=timeout)


def unique_ns(prefix: str) -> str:
    """A namespace of its own for one run: `prefix` and 8 random hex digits."""
    return f"{prefix}{uuid.uuid4().hex[:8]}"


def run_args(scenario: Path | str, out: Path, *, clock: str = "sim", robot: str | None = "point",
             namespace: str | None = None, listen: str | None = None,
             connect: Iterable[str] = (), extra: Iterable[str] = ()) -> list[str]:
    """Arguments of ``formation run`` (figures and foxglove.mcap off: tests that want them say so)."""
    args = ["run", str(scenario), "--out", str(out), "--clock", clock, "--no-figures", "--no-export"]
    if robot is not None:
        args += ["--robot", robot]
    if namespace is not None:
        args += ["--namespace", namespace]
    if listen is not None:
        args += ["--listen", listen]
    for endpoint in connect:
        args += ["--connect", endpoint]
    return args + list(extra)


def free_endpoint() -> str:
    """``tcp/127.0.0.1:PORT`` with a port that was free a moment ago."""
    return local_endpoint(free_tcp_port())


# --------------------------------------------------------------------------- results

def read_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())


def read_status(out: Path) -> dict[str, Any]:
    """Per-robot status of a finished run: ``status.json``, else ``run.json["status"]``."""
    out = Path(out)
    if (out / "status.json").is_file():
        return read_json(out / "status.json")
    return read_json(out / "run.json")["status"]


def rejections(status: Mapping[str, Any]) -> Counter[str]:
    """Rejected-message counters summed over every robot of a status document."""
    total: Counter[str] = Counter()
    for robot in status.values():
        total.update(robot["counters"]["rejected"])
    return total


def reference_trace(scenario: Path | str, robot: str | None = "point") -> Trace:
    """The reference simulator's trace of `scenario` (lockstep point robots match it exactly)."""
    sc = load(scenario)
    if robot is not None:
        sc = replace(sc, world=replace(sc.world, robot=robot))
    trace, _ = simulate_run(sc)
    return trace


def wait_until(condition: Callable[[], Any], timeout: float, *, interval: float = 0.02,
               what: str = "condition") -> Any:
    """Poll `condition` until it returns something truthy; raise ``TimeoutError`` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not met within {timeout:g} s")
        time.sleep(interval)


# --------------------------------------------------------------------------- /proc

# ProcStat, proc_stat, all_processes and cmdline: bus.procstat (the benchmarks read /proc through it too).


def descendants(pid: int) -> list[ProcStat]:
    """Every live descendant of `pid` (children, grandchildren...), by ppid, whatever their group."""
    children: dict[int, list[ProcStat]] = {}
    for st in all_processes():
        children.setdefault(st.ppid, []).append(st)
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child.pid)
    return out


def processes_with_arg(*values: str) -> list[ProcStat]:
    """Live processes whose argv holds every one of `values` as consecutive arguments."""
    want = list(values)
    out = []
    for st in all_processes():
        if st.pid == os.getpid() or st.state == "Z":
            continue
        argv = cmdline(st.pid)
        if any(argv[i:i + len(want)] == want for i in range(len(argv))):
            out.append(st)
    return out


def is_running(st: ProcStat) -> bool:
    """The very process of `st` (same pid and start time) still exists and is not a zombie."""
    now = proc_stat(st.pid)
    return now is not None and now.starttime == st.starttime and now.state != "Z"


def still_running(procs: Iterable[ProcStat], timeout: float = 0.0) -> list[ProcStat]:
    """The processes of `procs` still running after waiting up to `timeout` s for them to go."""
    procs = list(procs)
    deadline = time.monotonic() + timeout
    while True:
        alive = [p for p in procs if is_running(p)]
        if not alive or time.monotonic() >= deadline:
            return alive
        time.sleep(0.05)


def kill_tree(pid: int, extra: Iterable[ProcStat] = ()) -> None:
    """SIGKILL `pid`'s descendants (and `extra`, e.g. ones seen earlier), then `pid`; by pid only."""
    targets = {p.pid: p for p in extra}
    targets.update({p.pid: p for p in descendants(pid)})
    for st in targets.values():
        if is_running(st):
            try:
                os.kill(st.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


# --------------------------------------------------------------------------- zenoh

@contextmanager
def listening_peer(namespace: str = "formation") -> Iterator[tuple[zenoh.Session, str]]:
    """A Zenoh peer of our own listening on a free loopback endpoint: ``(session, endpoint)``.

    Open it *before* the run and pass the endpoint as the run's ``--connect``:
    every child then dials it when its session opens, so the peer is linked to
    the world and to every robot (and its subscribers are declared to them)
    before any of them can start. A peer that dialled the run instead would
    race it: ``open()`` retries an endpoint that is not up yet only every
    1-4 s, and a short lockstep run can be over by then.
    """
    endpoint = free_endpoint()
    with open_session(NetOptions(namespace=namespace, listen=(endpoint,))) as session:
        yield session, endpoint


def alive_keys(namespace: str, n_agents: int, *, world: bool = True) -> set[str]:
    """Liveliness tokens of a run's robots 1..N (and its world)."""
    out = {keys.token_key(namespace, "alive", keys.agent_role(i)) for i in range(1, n_agents + 1)}
    if world:
        out.add(keys.token_key(namespace, "alive", keys.WORLD_ROLE))
    return out


def wait_for_tokens(watch: TokenWatch, want: Iterable[str], timeout: float,
                    proc: FormationProcess | None = None, *, gone_counts: bool = False) -> None:
    """Wait until every token of `want` is alive; fail early if `proc` exits meanwhile.

    With ``gone_counts``, a token that was seen and has left since counts too
    (a short run may end before the watcher looks for it).
    """
    want = set(want)
    deadline = time.monotonic() + timeout
    while True:
        missing = watch.wait_for(want, 0.2)
        if gone_counts:
            missing -= set(watch.left)
        if not missing:
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"exited before {sorted(missing)} came up:\n{proc.describe()}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"no sign of {sorted(missing)} within {timeout:g} s")


class TickWatch:
    """The newest lockstep/real-time tick of a run's world (``<ns>/world/tick``)."""

    def __init__(self, session: zenoh.Session, namespace: str) -> None:
        self._cond = threading.Condition()
        self._last: bytes | None = None
        self.count = 0
        self._sub = session.declare_subscriber(keys.tick_key(namespace), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()  # decoded by the reader, not here
        with self._cond:
            self._last = payload
            self.count += 1
            self._cond.notify_all()

    @property
    def step(self) -> int:
        """Step of the newest tick; -1 before the first."""
        with self._cond:
            last = self._last
        return -1 if last is None else int(wire.decode(last, kind="tick")["step"])

    def wait_for_step(self, step: int, timeout: float, proc: FormationProcess | None = None) -> int:
        """Block until a tick of at least `step` arrived; fail early if `proc` exits."""
        deadline = time.monotonic() + timeout
        while True:
            if self.step >= step:
                return self.step
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"exited before tick {step}:\n{proc.describe()}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"no tick {step} within {timeout:g} s (newest {self.step})")
            with self._cond:
                self._cond.wait(0.2)

    def close(self) -> None:
        self._sub.undeclare()
