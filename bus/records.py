"""Local records: every process writes what it publishes; the orchestrator merges them at the end.

Floor 3 (plumbing). No process records anyone else's traffic while a run
goes: the world, every robot and the orchestrator (its control, schedule and
fault messages) each append what they put to their own MCAP file,
``<record dir>/<stem>.mcap`` (:func:`record_stem`: ``agent-3``, ``world``,
``orchestrator``), with the key as the channel, the bytes as published and
the put's wall time as log time (:class:`RecordedPublisher`). The file is
unchunked and every message reaches the OS as it is put, a burst of puts
(a robot's command and estimate, a world tick's messages) with its last one
(:class:`bus.recording.Recorder` with ``chunked=False``), so a SIGKILLed
process loses nothing it published before it waited again; its record only lacks the footer, and
:func:`bus.recording.read_recording` reads it to its last whole message. A
process started again in the same directory writes ``<stem>.1.mcap``,
``<stem>.2.mcap``, ...: each life keeps its own file.

At the end the orchestrator merges every record into ``DIR/recording.mcap``
in log-time order (:func:`merge_records`), the file every reader of a run
takes (results, replay, plots, export). A process spawned by the orchestrator
writes under ``DIR/records`` directly; one on another host or in a container
keeps its record where it runs and serves it on ``<ns>/record/<role>``
(:class:`RecordServer`) once closed, in chunks of :data:`CHUNK_BYTES`; the
orchestrator fetches it (:func:`fetch_record`) while the process waits for it
to leave. A record that cannot be fetched is named, with the ``formation
merge`` command that adds it later.

The query protocol (msgpack maps): ``<ns>/record/<role>`` with no parameter
answers ``{"files": [[name, size], ...], "open": bool}``; with
``file=<name>;offset=<o>`` it answers ``{"name", "offset", "data", "size"}``
(at most :data:`CHUNK_BYTES` of data). ``open`` is true while the process
still writes its record (the fetcher asks again).
"""

from __future__ import annotations

import functools
import heapq
import json
import os
import re
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from bus import keys
from bus.recording import RecordedMessage, Recorder, read_recording

__all__ = [
    "CHUNK_BYTES",
    "FETCH_LIVE_WAIT_S",
    "FETCH_WAIT_S",
    "MergedSource",
    "RECORDS_DIR",
    "RecordServer",
    "RecordedPublisher",
    "default_record_dir",
    "counters_metadata",
    "fetch_record",
    "is_record_name",
    "merge_records",
    "open_record",
    "record_files",
    "record_stem",
]

#: Bytes of a record one reply carries.
CHUNK_BYTES = 256 * 1024
#: How long the orchestrator asks a process for its record while it is still open or not yet reachable [s].
FETCH_WAIT_S = 10.0
#: ... and a process that was still up when the run stopped: it serves its record while it waits for the
#: orchestrator to leave (``bus.node.STOP_WAIT_S``, 60 s), so it is asked for nearly as long, through a lossy
#: or briefly cut link (a reply lost is asked for again, from where the copy got) [s].
FETCH_LIVE_WAIT_S = 50.0
#: A fetch still waiting says so this often [s].
FETCH_PROGRESS_S = 5.0
#: How long one chunk query may take [s].
CHUNK_QUERY_S = 5.0
RECORDS_DIR = "records"


def record_stem(role: str) -> str:
    """The file stem of a role's record: ``agent/3`` -> ``agent-3``; ``world``, ``orchestrator`` as they are."""
    return role.replace("/", "-")


_ANY_RECORD = re.compile(r"[a-z]+(-[0-9]+)?(\.[0-9]+)?\.mcap")


@functools.lru_cache(maxsize=256)
def _name_re(stem: str) -> re.Pattern[str]:
    return re.compile(rf"{re.escape(stem)}(\.[0-9]+)?\.mcap")


def is_record_name(name: str) -> bool:
    """Whether ``name`` is a record's file name (``world.mcap``, ``agent-3.mcap``, ``agent-3.1.mcap``, ...)."""
    return _ANY_RECORD.fullmatch(name) is not None


def record_files(directory: Path, stem: str | None = None) -> list[Path]:
    """The record files in ``directory`` (of one ``stem`` only, if given), each life in the order it began."""
    if not directory.is_dir():
        return []

    def order(p: Path) -> tuple[str, int]:
        base, _, life = p.name[:-len(".mcap")].partition(".")
        return base, int(life) if life else 0

    pattern = _ANY_RECORD if stem is None else _name_re(stem)
    found = [p for p in directory.iterdir() if p.is_file() and pattern.fullmatch(p.name)]
    return sorted(found, key=order)


def default_record_dir(namespace: str, start_t: float) -> Path:
    """Where a process with no ``--record-dir`` keeps its record: one directory per run (namespace and start
    time) under the system's temporary directory, so a process started again in the same place finds its
    earlier lives and a later run never serves them."""
    return Path(tempfile.gettempdir()) / "formation-records" / f"{namespace}-{int(round(start_t * 1000))}"


def open_record(directory: Path, role: str) -> Recorder:
    """A new unchunked record for ``role`` in ``directory``: ``<stem>.mcap``, or the first free ``<stem>.k.mcap``."""
    directory.mkdir(parents=True, exist_ok=True)
    stem = record_stem(role)
    path, life = directory / f"{stem}.mcap", 0
    while path.exists():
        life += 1
        path = directory / f"{stem}.{life}.mcap"
    return Recorder(path, chunked=False)


class RecordedPublisher:
    """A Zenoh publisher whose every put also goes to the process's local record (when one is open)."""

    __slots__ = ("_pub", "_record", "key")

    def __init__(self, pub: zenoh.Publisher, key: str, record: Callable[[], Recorder | None]) -> None:
        self._pub, self.key, self._record = pub, key, record

    def put(self, payload: bytes, *, attachment: bytes | None = None, more: bool = False) -> None:
        """Put ``payload`` and record it. ``more``: another put of the same burst follows at once (before any
        wait), whose record write hands both to the OS (:meth:`bus.recording.Recorder.record`, ``flush``)."""
        if attachment is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=attachment)
        rec = self._record()
        if rec is not None and not rec.closed:  # closed: the process is ending (nothing it puts then counts)
            rec.append(self.key, payload, flush=not more)

    def undeclare(self) -> None:
        self._pub.undeclare()


class RecordServer:
    """Serve one role's record files of a directory on ``<ns>/record/<role>`` (module docstring).

    :meth:`set_open` says whether the newest life's record is still being written; :meth:`fetched` whether,
    once closed, every file has been read to its end by a query (the orchestrator has it all).
    The callback reads files only when asked (at the end of a run)."""

    def __init__(self, directory: Path, role: str, namespace: str) -> None:
        self.directory, self.role, self.stem = directory, role, record_stem(role)
        self.key = keys.record_key(namespace, role)
        self._open = True
        self._lock = threading.Lock()
        self._served: dict[str, int] = {}  # file -> its size when a reply reached its end, the record closed

    def set_open(self, is_open: bool) -> None:
        with self._lock:
            self._open = is_open

    def fetched(self) -> bool:
        """Whether the record is closed and each of its files was served to its end at its present size."""
        with self._lock:
            if self._open:
                return False
            try:
                files = [(p.name, p.stat().st_size) for p in record_files(self.directory, self.stem)]
            except OSError:
                return False
            return all(self._served.get(name) == size for name, size in files)

    def on_query(self, query: zenoh.Query) -> None:
        name = query.parameters.get("file")
        try:
            if name is None:
                with self._lock:
                    files = [[p.name, p.stat().st_size] for p in record_files(self.directory, self.stem)]
                    reply: dict[str, Any] = {"files": files, "open": self._open}
            else:
                if not _name_re(self.stem).fullmatch(name):
                    return  # not one of ours: no answer
                offset = int(query.parameters.get("offset") or 0)
                path = self.directory / name
                with open(path, "rb") as fh:
                    size = os.fstat(fh.fileno()).st_size
                    fh.seek(max(offset, 0))
                    data = fh.read(CHUNK_BYTES)
                reply = {"name": name, "offset": offset, "data": data, "size": size}
                if max(offset, 0) + len(data) >= size:
                    with self._lock:
                        if not self._open:
                            self._served[name] = size
        except (OSError, ValueError):
            return
        query.reply(self.key, msgpack.packb(reply, use_bin_type=True))


def _ask(session: zenoh.Session, selector: str, timeout: float) -> dict[str, Any] | None:
    for r in session.get(selector, timeout=timeout):
        if r.ok is None:
            continue
        try:
            doc = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
        except (ValueError, msgpack.UnpackException):
            continue
        if isinstance(doc, dict):
            return doc
    return None


def fetch_record(session: zenoh.Session, namespace: str, role: str, dest: Path,
                 wait: float = FETCH_WAIT_S, stop: Callable[[], bool] | None = None,
                 say: Callable[[str], None] | None = None) -> tuple[list[Path], str | None]:
    """Copy ``role``'s record files from its process into ``dest``; returns the files written and, if the
    fetch failed or stayed incomplete, why (one phrase).

    The listing is asked for until it says the record is closed, and a chunk whose answer does not come is
    asked for again from the same offset, for at most ``wait`` seconds in all; a file already in ``dest``
    with the same size is not fetched again. ``say`` hears, every :data:`FETCH_PROGRESS_S` while the fetch
    is still waiting, what it waits for."""
    key = keys.record_key(namespace, role)
    started = time.monotonic()
    deadline = started + wait
    next_say = started + FETCH_PROGRESS_S

    def waited(what: str) -> bool:
        """Whether to ask again (time left, not stopped); says what it waits for now and then."""
        nonlocal next_say
        now = time.monotonic()
        if now > deadline or (stop is not None and stop()):
            return False
        if say is not None and now >= next_say:
            say(f"{what}: asking again ({now - started:.0f} s of {wait:.0f} s)")
            next_say = now + FETCH_PROGRESS_S
        time.sleep(0.1)
        return True

    listing: dict[str, Any] | None = None
    while True:
        listing = _ask(session, key, min(2.0, max(wait, 0.1)))
        if listing is not None and not listing.get("open"):
            break
        if not waited("no listing yet" if listing is None else "its record is still open"):
            if listing is None:
                return [], "no answer"
            break  # still open: take what it has (cut at the time of asking)
    files = listing.get("files")
    if not isinstance(files, list):
        return [], "a malformed listing"
    stem = record_stem(role)
    dest.mkdir(parents=True, exist_ok=True)
    got: list[Path] = []
    for entry in files:
        if not (isinstance(entry, list) and len(entry) == 2 and isinstance(entry[0], str)
                and _name_re(stem).fullmatch(entry[0]) and isinstance(entry[1], int)):
            return got, "a malformed listing"
        name, size = entry
        target = dest / name
        if target.is_file() and target.stat().st_size == size:
            got.append(target)
            continue
        part = dest / f".{name}.part"
        with open(part, "wb") as fh:
            offset = 0
            while offset < size:
                chunk = _ask(session, f"{key}?file={name};offset={offset}", CHUNK_QUERY_S)
                data = chunk.get("data") if chunk is not None else None
                if chunk is None or not isinstance(data, bytes) or chunk.get("offset") != offset or not data:
                    if chunk is None and waited(f"{name} at byte {offset} of {size}"):
                        continue  # no answer (a lost reply, a link cut for a moment): ask again from here
                    break
                fh.write(data)
                offset += len(data)
        if offset < size:
            part.unlink(missing_ok=True)
            return got, f"{name} stopped at byte {offset} of {size}"
        part.replace(target)
        got.append(target)
    if listing.get("open"):
        return got, "its record was still open (cut where it was)"
    return got, None


@dataclass(frozen=True)
class MergedSource:
    """What a merge took from one record."""

    path: Path
    messages: int
    truncated: bool
    skipped_bytes: int


def _stamped(reader: Iterable[RecordedMessage], k: int) -> Iterator[tuple[int, int, RecordedMessage]]:
    for m in reader:
        yield m.log_time_ns, k, m


def merge_records(sources: Iterable[Path], out: Path) -> list[MergedSource]:
    """Merge records into one chunked MCAP ``out`` in log-time order (ties: the order of ``sources``).

    Each source's metadata records come along, renamed ``<name>/<source stem>``; a source cut short (a
    killed process) is read up to its last whole message (:attr:`MergedSource.truncated` says so). The
    result is written to a temporary file beside ``out`` and renamed, so a reader never sees half a merge.
    """
    sources = list(sources)
    readers = [read_recording(p) for p in sources]
    tmp = out.with_name(f".{out.name}.merging")
    counts = [0] * len(sources)
    try:
        with Recorder(tmp) as rec:
            for _, k, m in heapq.merge(*(_stamped(r, k) for k, r in enumerate(readers))):
                rec.record(m.key, m.payload, m.log_time_ns)
                counts[k] += 1
            for p, r in zip(sources, readers, strict=True):
                for name, data in r.metadata:
                    rec.add_metadata(f"{name}/{p.stem}", data)
        tmp.replace(out)
    finally:
        for r in readers:
            r.close()
        tmp.unlink(missing_ok=True)
    return [MergedSource(p, c, r.truncated, r.skipped_bytes) for p, c, r in zip(sources, counts, readers,
                                                                               strict=True)]


def counters_metadata(counters: dict[str, Any]) -> dict[str, str]:
    """A process's end-of-run counters as an MCAP metadata map (each value JSON)."""
    return {k: json.dumps(v, sort_keys=True, default=str) for k, v in counters.items()}
