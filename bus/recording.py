"""Record every Zenoh message of a run to an MCAP file, and read it back.

Floor 3 (plumbing): the MCAP recorder and reader.

The orchestrator records ``<ns>/**`` to ``DIR/recording.mcap``:

* one MCAP channel per Zenoh key expression (topic = the key), message encoding
  ``"msgpack"``, no schema (schema id 0, which MCAP defines as "no schema");
* ``log_time`` = receive time in ns since the Unix epoch (:func:`time.time_ns`);
* ``publish_time`` = the sample's Zenoh timestamp if it carries one, else ``log_time``;
* ``sequence`` = a per-channel counter starting at 0 (wraps at 2**32, MCAP's uint32).

Crash safety
------------
The file is chunked (zstd by default) and a background thread calls
:meth:`mcap.writer.Writer.flush` every ``flush_interval_s`` (0.2 s by default) when
something new was recorded. ``Writer.flush`` closes the chunk in progress, writes it
and flushes the Python file buffer, so it reaches the OS page cache. Hence a
SIGKILLed process loses at most the messages recorded in the last
``flush_interval_s`` (plus the time one flush takes): the kernel still writes the page
cache. We do not ``fsync`` while recording (a power loss may lose more); ``close``
does. The tail of a killed file may end inside a record and has no summary or footer:
:func:`read_recording` reads the file as a stream and stops cleanly there.

Throughput
----------
``benchmarks/README.md`` ("Recorder throughput") has the figures measured
when the recorder was written: tens of thousands of messages a second, far
above what a run of N = 50 robots at 20 Hz needs (1 000-3 000 msg/s).
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import IO, Literal

import zenoh
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

__all__ = [
    "DEFAULT_CAPACITY",
    "DEFAULT_FLUSH_INTERVAL_S",
    "DEFAULT_POLL_INTERVAL_S",
    "InvalidRecordingError",
    "RecordedMessage",
    "Recorder",
    "RecorderClosedError",
    "RecordingReader",
    "ZenohRecorder",
    "keys_in",
    "read_recording",
]

#: Upper bound (s) on how long a recorded message may sit in user-space buffers.
DEFAULT_FLUSH_INTERVAL_S = 0.2
#: Samples a :class:`ZenohRecorder` channel holds: 16 s of backlog at 1 000 msg/s.
DEFAULT_CAPACITY = 16384
#: How long a :class:`ZenohRecorder` sleeps when its channel is empty [s].
DEFAULT_POLL_INTERVAL_S = 0.004
MESSAGE_ENCODING = MessageEncoding.MessagePack  # "msgpack"
NO_SCHEMA_ID = 0
LIBRARY = "zenoh-formation/recording"

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_UINT32_MASK = 0xFFFF_FFFF
# An MCAP Message record: opcode, record length, then channel id, sequence, log and publish time, data.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIELDS = 2 + 4 + 8 + 8


#: The 8 bytes every MCAP file starts (and a complete one ends) with (the mcap writer's own constant).
MCAP_MAGIC = MCAP0_MAGIC


class RecorderClosedError(RuntimeError):
    """Raised by :meth:`Recorder.record` after the recorder was closed."""


class InvalidRecordingError(ValueError):
    """Raised when a file is not an MCAP recording (bad magic, unknown channel)."""


# --------------------------------------------------------------------------- writing


class Recorder:
    """Append Zenoh messages to an MCAP file; thread-safe; flushed as it goes.

    Parameters
    ----------
    path : str or os.PathLike
        File to create (truncated if it exists).
    flush_interval_s : float, optional
        Bound, in seconds, on how long a recorded message may stay in user-space
        buffers before it is handed to the OS (see the module docstring).
    compression : {"zstd", "lz4", "none"}, optional
        Compression of each chunk.
    chunk_size : int, optional
        Bytes after which a chunk is closed even before the next periodic flush.
    chunked : bool, optional
        False: no chunks and no compression; each message is handed to the OS
        as it is recorded (one ``write``), so a SIGKILL loses none. What a
        process's local record of its own messages uses (:mod:`bus.records`):
        a few messages a step, where a chunk per flush would cost more.

    Raises
    ------
    ValueError
        If ``flush_interval_s`` or ``chunk_size`` is not positive or ``compression``
        is unknown.

    Examples
    --------
    >>> with Recorder("run/recording.mcap") as rec:  # doctest: +SKIP
    ...     rec.record("ns/agent/1/estimate", msgpack.packb({"x": 1.0}))
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        chunk_size: int = 1024 * 1024,
        chunked: bool = True,
    ) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size!r}")
        if compression not in _COMPRESSION:
            raise ValueError(
                f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}"
            )
        self.path = os.fspath(path)
        self.flush_interval_s = float(flush_interval_s)
        self._lock = threading.Lock()
        self._file: IO[bytes] = open(self.path, "wb")  # closed in close()
        try:
            self._writer = Writer(
                self._file,
                chunk_size=chunk_size,
                compression=_COMPRESSION[compression],
                use_chunking=chunked,
                # unchunked: record() writes each message record itself (below), which the writer's
                # statistics would not count; readers take the messages from the data section
                use_statistics=chunked,
            )
            self._writer.start(profile="", library=LIBRARY)
            self._file.flush()
        except BaseException:
            self._file.close()
            raise
        self._channels: dict[str, int] = {}
        self._sequences: dict[int, int] = {}
        self._count = 0
        self._flushed_count = 0
        self._closed = False
        self.chunked = chunked
        self._stop_flusher = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_periodically, name="recorder-flush", daemon=True
        )
        if chunked:  # unchunked: every message reaches the OS as it is recorded (record())
            self._flusher.start()

    # -- context manager
    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- state
    @property
    def message_count(self) -> int:
        """Number of messages recorded so far."""
        return self._count

    @property
    def flushed_count(self) -> int:
        """Number of messages handed to the OS; these survive a SIGKILL."""
        return self._flushed_count

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    # -- recording
    def record(
        self,
        key: str,
        payload: bytes,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
        flush: bool = True,
    ) -> None:
        """Append one message.

        Parameters
        ----------
        key : str
            Zenoh key expression; becomes the MCAP channel topic.
        payload : bytes
            msgpack payload, stored unchanged.
        log_time_ns : int, optional
            Receive time in ns since the Unix epoch; :func:`time.time_ns` if omitted.
        publish_time_ns : int, optional
            Publish time in ns; ``log_time_ns`` if omitted.
        flush : bool, optional
            Unchunked: hand the file's buffer to the OS now (the default). False when another record of the
            same burst follows at once (a robot's command before its estimate, a world tick's poses before
            its tick): the burst then reaches the OS with its last message, one system call for all.

        Raises
        ------
        RecorderClosedError
            If the recorder was closed.
        ValueError
            If ``key`` is empty or a time is negative.
        TypeError
            If ``payload`` is not bytes-like.
        """
        if not key:
            raise ValueError("key must be a non-empty string")
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
        if log_time_ns is None:
            log_time_ns = time.time_ns()
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        if log_time_ns < 0 or publish_time_ns < 0:
            raise ValueError("times must be >= 0 ns")
        with self._lock:
            if self._closed:
                raise RecorderClosedError(f"recorder for {self.path} is closed")
            channel_id = self._channels.get(key)
            if channel_id is None:
                channel_id = self._writer.register_channel(
                    topic=key, message_encoding=MESSAGE_ENCODING, schema_id=NO_SCHEMA_ID
                )
                self._channels[key] = channel_id
                self._sequences[channel_id] = 0
                if not self.chunked:  # the writer keeps an unchunked Channel record until its next write
                    self._writer._Writer__flush()  # type: ignore[attr-defined]  # noqa: SLF001
            sequence = self._sequences[channel_id]
            self._sequences[channel_id] = (sequence + 1) & _UINT32_MASK
            if self.chunked:
                self._writer.add_message(
                    channel_id=channel_id,
                    log_time=log_time_ns,
                    data=bytes(payload),
                    publish_time=publish_time_ns,
                    sequence=sequence,
                )
            else:  # the MCAP Message record as the writer would build it, in one write (a third of its cost)
                self._file.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, _MESSAGE_FIELDS + len(payload), channel_id,
                                                    sequence, log_time_ns, publish_time_ns) + payload)
                if flush:
                    self._file.flush()
                    self._flushed_count = self._count + 1
            self._count += 1

    def append(self, key: str, payload: bytes, flush: bool = True) -> None:
        """:meth:`record` for a caller that made ``key`` and ``payload`` itself and logs them now (a process's
        own puts, :class:`bus.records.RecordedPublisher`): the same record, without the argument checks, which
        every put of a period paid. Unchunked, a known channel; anything else goes through :meth:`record`.

        Raises
        ------
        RecorderClosedError
            If the recorder was closed.
        """
        channel_id = self._channels.get(key)
        if channel_id is None or self.chunked:
            self.record(key, payload, flush=flush)
            return
        now = time.time_ns()
        with self._lock:
            if self._closed:
                raise RecorderClosedError(f"recorder for {self.path} is closed")
            sequences = self._sequences
            sequence = sequences[channel_id]
            sequences[channel_id] = (sequence + 1) & _UINT32_MASK
            self._file.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, _MESSAGE_FIELDS + len(payload), channel_id,
                                                sequence, now, now) + payload)
            if flush:
                self._file.flush()
                self._flushed_count = self._count + 1
            self._count += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Append an MCAP metadata record (``name``, string to string); readers of messages skip it."""
        with self._lock:
            if self._closed:
                raise RecorderClosedError(f"recorder for {self.path} is closed")
            self._writer.add_metadata(name, data)
            self._file.flush()

    def flush(self) -> None:
        """Write the chunk in progress and flush the file buffer to the OS now."""
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        if self._closed or self._flushed_count == self._count:
            return
        self._writer.flush()
        self._flushed_count = self._count

    def _flush_periodically(self) -> None:
        while not self._stop_flusher.wait(self.flush_interval_s):
            self.flush()

    def close(self) -> None:
        """Write the summary and footer, fsync and close the file. Idempotent."""
        self._stop_flusher.set()
        if self._flusher.is_alive() and threading.current_thread() is not self._flusher:
            self._flusher.join()
        with self._lock:
            if self._closed:
                return
            try:
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
                self._flushed_count = self._count
            finally:
                self._closed = True
                self._file.close()


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One recorded message.

    Attributes
    ----------
    key : str
        Zenoh key expression (the MCAP topic).
    payload : bytes
        msgpack payload as received.
    log_time_ns : int
        Receive time, ns since the Unix epoch.
    """

    key: str
    payload: bytes
    log_time_ns: int


class _Truncated(Exception):
    """The file ended inside a record."""


class _StrictStream:
    """File wrapper whose ``read(n)`` returns exactly ``n`` bytes or raises.

    mcap's :class:`~mcap.stream_reader.StreamReader` accepts a short read of a
    message's data as the whole message, which would silently return a cut payload
    at the tail of a killed recording; this wrapper turns every short read into
    :class:`_Truncated`.
    """

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        data = self._raw.read(n)
        self.pos += len(data)
        if n >= 0 and len(data) < n:
            raise _Truncated
        return data


class RecordingReader(Iterator[RecordedMessage]):
    """Iterator over the messages of a recording, in file (= receive) order.

    Works on complete files and on files cut short by a killed writer: it stops at
    the first incomplete record without raising. After iteration, :attr:`truncated`
    says whether the footer was missing and :attr:`skipped_bytes` how many bytes after
    the last complete record were ignored.

    Parameters
    ----------
    path : str or os.PathLike
        MCAP file written by :class:`Recorder` (or any schema-less MCAP file).

    Raises
    ------
    InvalidRecordingError
        While iterating, if the file does not start with the MCAP magic or a message
        refers to a channel never declared.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.truncated = False
        self.skipped_bytes = 0
        #: The file's metadata records seen so far, ``(name, data)``, in file order.
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self._messages = self._generate()

    def __iter__(self) -> RecordingReader:
        return self

    def __next__(self) -> RecordedMessage:
        return next(self._messages)

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Stop iterating and close the file."""
        self._messages.close()

    def _generate(self) -> Generator[RecordedMessage, None, None]:
        topics: dict[int, str] = {}
        with open(self.path, "rb") as raw:
            size = os.fstat(raw.fileno()).st_size
            stream = _StrictStream(raw)
            # validate_crcs: a chunk is checked against its CRC; the tail of a killed
            # run is short, never corrupt, so a mismatch is a real error.
            reader = StreamReader(stream, validate_crcs=True)  # type: ignore[arg-type]
            good_end = 0
            try:
                for record in reader.records:
                    good_end = stream.pos
                    if isinstance(record, Channel):
                        topics[record.id] = record.topic
                    elif isinstance(record, Message):
                        topic = topics.get(record.channel_id)
                        if topic is None:
                            raise InvalidRecordingError(
                                f"{self.path}: message on undeclared channel "
                                f"{record.channel_id}"
                            )
                        yield RecordedMessage(topic, record.data, record.log_time)
                    elif isinstance(record, Metadata):
                        self.metadata.append((record.name, dict(record.metadata)))
                # The stream ends only after the footer and the closing magic.
                return
            except InvalidMagic as exc:
                raise InvalidRecordingError(f"{self.path}: {exc}") from exc
            except (_Truncated, EndOfFile, struct.error):
                pass
            self.truncated = True
            self.skipped_bytes = size - good_end


def read_recording(path: str | os.PathLike[str]) -> RecordingReader:
    """Iterate over the messages of a recording, complete or cut short.

    Parameters
    ----------
    path : str or os.PathLike
        The ``recording.mcap`` file.

    Returns
    -------
    RecordingReader
        An iterator of :class:`RecordedMessage` in file order; its ``truncated`` and
        ``skipped_bytes`` attributes are set once it is exhausted.
    """
    return RecordingReader(path)


def keys_in(path: str | os.PathLike[str]) -> dict[str, int]:
    """Count the messages of a recording per key.

    Parameters
    ----------
    path : str or os.PathLike
        The ``recording.mcap`` file (a truncated one is fine).

    Returns
    -------
    dict of str to int
        Message count per key, in order of first appearance.
    """
    counts: dict[str, int] = {}
    with read_recording(path) as messages:
        for message in messages:
            counts[message.key] = counts.get(message.key, 0) + 1
    return counts


# --------------------------------------------------------------------------- zenoh


class ZenohRecorder:
    """Subscribe to a key expression and feed every sample to a :class:`Recorder`.

    One subscriber with a :class:`zenoh.handlers.RingChannel` (or ``FifoChannel``)
    takes the samples off Zenoh's network thread without running Python there
    (``docs/zenoh.md``, head-of-line blocking); a draining thread empties the channel
    every ``poll_interval_s`` and writes what it holds. Polling, not a blocking
    ``recv()`` per sample: a lockstep run delivers ~17 samples a step to the
    recorder, and a blocking receive wakes a Python thread (and hands over the
    GIL) for each one, on a machine whose 2 cores the run already keeps busy.

    Parameters
    ----------
    session : zenoh.Session
        An open session; it must outlive :meth:`stop`.
    key_expr : str
        What to record, e.g. ``"ns/**"``.
    recorder : Recorder
        Destination; :meth:`stop` closes it (the adapter takes ownership).
    capacity : int, optional
        Samples the channel holds while the draining thread is behind.
    poll_interval_s : float, optional
        How long the draining thread sleeps when the channel is empty [s].
    channel : {"ring", "fifo"}, optional
        ``"ring"`` (default) drops the oldest samples when full and never slows the
        network. Drops are not observable through zenoh-python's API, so they are
        not counted; check publishers' sequence numbers offline if it matters.
        ``"fifo"`` loses nothing but blocks this session's network thread when full.

    Notes
    -----
    ``log_time`` is the time the draining thread took the sample off the channel:
    up to ``poll_interval_s`` after its arrival. DELETE samples carry no
    message and are counted in :attr:`deletes_skipped`, not recorded.
    :meth:`stop` records what the channel holds before it undeclares the
    subscriber (zenoh-python drops a channel's queued samples on undeclare).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        recorder: Recorder,
        *,
        capacity: int = DEFAULT_CAPACITY,
        channel: Literal["ring", "fifo"] = "ring",
        poll_interval_s: float = DEFAULT_POLL_INTERVAL_S,
    ) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity!r}")
        if not poll_interval_s > 0:
            raise ValueError(f"poll_interval_s must be > 0, got {poll_interval_s!r}")
        if channel not in ("ring", "fifo"):
            raise ValueError(f"channel must be 'ring' or 'fifo', got {channel!r}")
        self._session = session
        self.key_expr = key_expr
        self.recorder = recorder
        self._capacity = capacity
        self._channel = channel
        self._subscriber: zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]] | None
        self._subscriber = None
        self._thread: threading.Thread | None = None
        self._cond = threading.Condition()
        self._recorded = 0
        self._deletes_skipped = 0
        self._counts: dict[str, int] = {}
        self._error: BaseException | None = None
        self._stopped = False
        self._poll_s = float(poll_interval_s)
        self._stopping = threading.Event()

    def __enter__(self) -> ZenohRecorder:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def recorded(self) -> int:
        """Number of samples written to the recorder so far."""
        return self._recorded

    @property
    def deletes_skipped(self) -> int:
        """Number of DELETE samples seen and not recorded."""
        return self._deletes_skipped

    def counts(self) -> dict[str, int]:
        """Return a snapshot of the number of samples recorded per key."""
        with self._cond:
            return dict(self._counts)

    def start(self) -> None:
        """Declare the subscriber and start the draining thread.

        Raises
        ------
        RuntimeError
            If already started or stopped.
        """
        if self._subscriber is not None or self._stopped:
            raise RuntimeError("ZenohRecorder can be started once")
        handler: zenoh.handlers.RingChannel[zenoh.Sample] | zenoh.handlers.FifoChannel[
            zenoh.Sample
        ]
        if self._channel == "ring":
            handler = zenoh.handlers.RingChannel(self._capacity)
        else:
            handler = zenoh.handlers.FifoChannel(self._capacity)
        self._subscriber = self._session.declare_subscriber(self.key_expr, handler)
        # The thread polls the handler, not the subscriber: a blocked
        # Subscriber.recv() borrows the subscriber and makes undeclare() fail.
        self._thread = threading.Thread(
            target=self._drain,
            args=(self._subscriber.handler,),
            name=f"recorder-drain[{self.key_expr}]",
            daemon=True,
        )
        self._thread.start()

    def _drain(self, handler: zenoh.handlers.Handler[zenoh.Sample]) -> None:
        try:
            while True:
                try:
                    sample = handler.try_recv()
                except zenoh.ZError:
                    return  # the channel was closed under us (the session went first)
                if sample is None:
                    if self._stopping.is_set():
                        return  # stop(): everything queued has been recorded
                    self._stopping.wait(self._poll_s)
                    continue
                log_time_ns = time.time_ns()
                if sample.kind != zenoh.SampleKind.PUT:
                    with self._cond:
                        self._deletes_skipped += 1
                    continue
                key = str(sample.key_expr)
                timestamp = sample.timestamp
                publish_time_ns = (
                    timestamp.get_time_as_ntp64().as_nanos()
                    if timestamp is not None
                    else log_time_ns
                )
                payload = sample.payload.to_bytes()
                self.recorder.record(key, payload, log_time_ns, publish_time_ns)
                with self._cond:
                    self._recorded += 1
                    self._counts[key] = self._counts.get(key, 0) + 1
                    self._cond.notify_all()
        except BaseException as exc:  # surfaced by stop()
            self._error = exc
            with self._cond:
                self._cond.notify_all()

    def wait_for(self, count: int, timeout: float) -> bool:
        """Block until at least ``count`` samples were recorded.

        Parameters
        ----------
        count : int
            Number of recorded samples to wait for.
        timeout : float
            Seconds to wait at most.

        Returns
        -------
        bool
            ``True`` if ``count`` was reached, ``False`` on timeout or if the draining
            thread stopped early.
        """
        with self._cond:
            return self._cond.wait_for(
                lambda: self._recorded >= count or self._error is not None, timeout
            ) and self._recorded >= count

    def stop(self) -> None:
        """Record what is still queued, undeclare the subscriber, close the recorder.

        Idempotent. Re-raises an error the draining thread met while recording.
        """
        if self._stopped:
            return
        self._stopped = True
        try:
            self._stopping.set()
            if self._thread is not None:
                self._thread.join()
            if self._subscriber is not None:
                try:
                    self._subscriber.undeclare()
                except zenoh.ZError:
                    pass  # the session was closed first: already undeclared
        finally:
            self.recorder.close()
        if self._error is not None:
            raise self._error
