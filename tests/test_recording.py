"""bus.recording: the MCAP round trip, a SIGKILLed writer, the Zenoh adapter (ZenohRecorder)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
import zenoh

from bus.recording import (
    InvalidRecordingError,
    Recorder,
    RecorderClosedError,
    ZenohRecorder,
    keys_in,
    read_recording,
)


def _payload(key_index: int, i: int) -> bytes:
    return msgpack.packb({"key": key_index, "i": i, "pad": bytes(i % 97)})


@pytest.mark.timeout(30)
def test_round_trip_order_payloads_and_counts(tmp_path: Path) -> None:
    path = tmp_path / "recording.mcap"
    keys = [f"ns/agent/{k}/estimate" for k in range(10)]
    sent = []
    with Recorder(path) as rec:
        for i in range(1000):
            key = keys[(i * 7) % 10]
            payload = _payload(keys.index(key), i)
            rec.record(key, payload, log_time_ns=1_000_000 + i)
            sent.append((key, payload, 1_000_000 + i))
        assert rec.message_count == 1000

    reader = read_recording(path)
    got = [(m.key, m.payload, m.log_time_ns) for m in reader]
    assert got == sent
    assert not reader.truncated
    assert reader.skipped_bytes == 0
    assert keys_in(path) == {key: 100 for key in keys}


@pytest.mark.timeout(30)
def test_file_is_standard_mcap(tmp_path: Path) -> None:
    """Other MCAP tools (seeking reader, summary) see channels, encoding, sequences."""
    from mcap.reader import make_reader

    path = tmp_path / "recording.mcap"
    with Recorder(path) as rec:
        for i in range(30):
            rec.record(f"ns/k{i % 3}", _payload(i % 3, i), log_time_ns=10 + i)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 30
        topics = {c.topic: c for c in summary.channels.values()}
        assert sorted(topics) == ["ns/k0", "ns/k1", "ns/k2"]
        assert {c.message_encoding for c in topics.values()} == {"msgpack"}
        assert {c.schema_id for c in topics.values()} == {0}
        sequences: dict[str, list[int]] = {}
        for _schema, channel, message in reader.iter_messages():
            sequences.setdefault(channel.topic, []).append(message.sequence)
            assert message.publish_time == message.log_time
        assert sequences == {t: list(range(10)) for t in topics}


@pytest.mark.timeout(30)
def test_truncated_at_every_byte_never_raises(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    with Recorder(path, flush_interval_s=1000) as rec:
        for i in range(40):
            rec.record(f"ns/k{i % 4}", _payload(i % 4, i))
            if i % 5 == 4:
                rec.flush()  # several chunks, so a cut can fall between them
    data = path.read_bytes()
    full = list(read_recording(path))
    cut = tmp_path / "cut.mcap"
    previous = 0
    for size in range(0, len(data), 7):
        cut.write_bytes(data[:size])
        reader = read_recording(cut)
        messages = list(reader)
        assert reader.truncated
        assert messages == full[: len(messages)]  # a prefix, no cut payload
        assert len(messages) >= previous
        previous = len(messages)
    assert previous >= 35  # only the last chunk is lost before the summary


@pytest.mark.timeout(30)
def test_rejects_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        Recorder(tmp_path / "a.mcap", flush_interval_s=0)
    with pytest.raises(ValueError):
        Recorder(tmp_path / "b.mcap", compression="gzip")  # type: ignore[arg-type]
    rec = Recorder(tmp_path / "c.mcap")
    with pytest.raises(ValueError):
        rec.record("", b"x")
    with pytest.raises(TypeError):
        rec.record("ns/x", "not bytes")  # type: ignore[arg-type]
    rec.close()
    rec.close()
    with pytest.raises(RecorderClosedError):
        rec.record("ns/x", b"x")
    not_mcap = tmp_path / "not.mcap"
    not_mcap.write_bytes(b"definitely not an mcap file")
    with pytest.raises(InvalidRecordingError):
        list(read_recording(not_mcap))


_CHILD = textwrap.dedent(
    """
    import sys, time
    from bus.recording import Recorder

    rec = Recorder(sys.argv[1], flush_interval_s=0.05)
    last = -1
    i = 0
    while True:
        rec.record(f"ns/agent/{i % 5}/estimate", i.to_bytes(8, "little") * 128)
        i += 1
        flushed = rec.flushed_count
        if flushed != last:
            print(flushed, flush=True)
            last = flushed
        time.sleep(0.0005)  # ~1 000-2 000 msg/s like a 50-robot run
    """
)


@pytest.mark.timeout(30)
def test_sigkilled_writer_keeps_what_it_flushed(tmp_path: Path) -> None:
    path = tmp_path / "recording.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    reported = 0
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            reported = int(line)
            if reported >= 500:
                break
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert reported >= 500

    reader = read_recording(path)
    messages = list(reader)
    assert reader.truncated
    assert len(messages) >= reported
    for i, message in enumerate(messages):
        assert message.key == f"ns/agent/{i % 5}/estimate"
        assert message.payload == i.to_bytes(8, "little") * 128
    assert sum(keys_in(path).values()) == len(messages)


# --------------------------------------------------------------------------- zenoh


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _peer_config(*, listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen is not None:
        conf.insert_json5("listen/endpoints", f'["{listen}"]')
    if connect is not None:
        conf.insert_json5("connect/endpoints", f'["{connect}"]')
    return conf


@pytest.fixture
def peers() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(_peer_config(listen=endpoint)) as recorder_side:
        with zenoh.open(_peer_config(connect=endpoint)) as publisher_side:
            yield recorder_side, publisher_side


def _wait_until_routed(recorder_side: zenoh.Session, publisher_side: zenoh.Session) -> None:
    """Wait until the publisher's session knows subscribers declared on the other side.

    Declarations travel in order over the one link, so once a probe subscriber
    declared last is reached, the recorder's subscriber declared before it is known.
    The probe key is outside ``testns`` so that probes are not recorded.
    """
    got = threading.Event()
    with recorder_side.declare_subscriber("probe/ready", lambda _sample: got.set()):
        with publisher_side.declare_publisher("probe/ready") as pub:
            for _ in range(200):
                pub.put(b"probe")
                if got.wait(0.05):
                    return
    raise AssertionError("peers never connected")


@pytest.mark.timeout(30)
def test_zenoh_recorder_records_namespace_only(
    tmp_path: Path, peers: tuple[zenoh.Session, zenoh.Session]
) -> None:
    recorder_side, publisher_side = peers
    path = tmp_path / "recording.mcap"
    zrec = ZenohRecorder(recorder_side, "testns/**", Recorder(path))
    zrec.start()
    try:
        _wait_until_routed(recorder_side, publisher_side)
        keys = ["testns/agent/1/estimate", "testns/world/pose/1"]
        with (
            publisher_side.declare_publisher(keys[0]) as estimate,
            publisher_side.declare_publisher(keys[1]) as pose,
        ):
            publisher_side.put("otherns/x", b"must not be recorded")
            for i in range(200):
                estimate.put(msgpack.packb({"i": i, "x": [0.1 * i, 0.2]}))
                pose.put(msgpack.packb({"i": i, "pose": [1.0, 2.0, 0.5]}))
        assert zrec.wait_for(400, timeout=10), zrec.counts()
    finally:
        zrec.stop()
    assert zrec.recorder.closed

    assert zrec.recorded == 400
    assert keys_in(path) == {keys[0]: 200, keys[1]: 200}
    messages = list(read_recording(path))
    for key in keys:
        mine = [msgpack.unpackb(m.payload)["i"] for m in messages if m.key == key]
        assert mine == list(range(200))
    assert len(messages) == 400
    times = [m.log_time_ns for m in messages]
    assert times == sorted(times)


@pytest.mark.timeout(30)
def test_zenoh_recorder_stop_drains_queue(
    tmp_path: Path, peers: tuple[zenoh.Session, zenoh.Session]
) -> None:
    """Samples still queued when stop() is called end up in the file."""
    recorder_side, publisher_side = peers
    path = tmp_path / "recording.mcap"
    with ZenohRecorder(recorder_side, "testns/**", Recorder(path), channel="fifo") as zrec:
        _wait_until_routed(recorder_side, publisher_side)
        with publisher_side.declare_publisher("testns/burst") as pub:
            for i in range(1000):
                pub.put(i.to_bytes(4, "little"))
        # One link delivers in order: once a local subscriber on the recorder's side
        # got the marker put last, all 1000 samples are in the recorder's channel,
        # drained or not; stop() (leaving the with) must record the rest.
        got_end = threading.Event()
        with recorder_side.declare_subscriber("testns/end", lambda _s: got_end.set()):
            publisher_side.put("testns/end", b"end")
            assert got_end.wait(5)
    counts = keys_in(path)
    assert counts["testns/burst"] == 1000
    assert zrec.recorded == sum(counts.values())


@pytest.mark.timeout(30)
def test_zenoh_recorder_stop_after_session_closed(tmp_path: Path) -> None:
    """Closing the session first ends the draining thread; stop() still closes the file."""
    path = tmp_path / "recording.mcap"
    session = zenoh.open(_peer_config())
    try:
        zrec = ZenohRecorder(session, "testns/**", Recorder(path))
        zrec.start()
        session.put("testns/local", b"\x01")
        assert zrec.wait_for(1, timeout=5)
    finally:
        session.close()
    zrec.stop()
    reader = read_recording(path)
    assert [(m.key, m.payload) for m in reader] == [("testns/local", b"\x01")]
    assert not reader.truncated
