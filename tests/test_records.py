"""Local records (bus.records): each process writes what it publishes, the orchestrator merges them.

Unit tests on real files and real Zenoh sessions, and one end-to-end run that
records the whole namespace centrally beside it (what the orchestrator used to
do) and compares the two recordings message for message.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import defaultdict
from pathlib import Path

import msgpack
import pytest
from e2e_helpers import (
    listening_peer,
    run_args,
    run_cli,
    unique_ns,
    wait_until,
)

from bus import keys
from bus.net import NetOptions, free_tcp_port, local_endpoint, open_session
from bus.recording import Recorder, ZenohRecorder, read_recording
from bus.records import (
    CHUNK_BYTES,
    RecordServer,
    fetch_record,
    merge_records,
    open_record,
    record_files,
    record_stem,
)
from formation.results.rundir import OutDirError, merge_dir_records


def test_a_role_s_lives_get_their_own_files_in_the_order_they_began(tmp_path: Path) -> None:
    assert record_stem("agent/12") == "agent-12" and record_stem("world") == "world"
    for _ in range(3):
        open_record(tmp_path, "agent/3").close()
    open_record(tmp_path, "agent/30").close()
    (tmp_path / "agent-3.x.mcap").write_bytes(b"")  # not a life of ours
    assert [p.name for p in record_files(tmp_path, "agent-3")] == ["agent-3.mcap", "agent-3.1.mcap", "agent-3.2.mcap"]
    assert [p.name for p in record_files(tmp_path)][:3] == ["agent-3.mcap", "agent-3.1.mcap", "agent-3.2.mcap"]


def test_an_unchunked_record_keeps_every_message_through_a_sigkill(tmp_path: Path) -> None:
    path = tmp_path / "agent-1.mcap"
    code = textwrap.dedent(f"""
        import sys
        from bus.recording import Recorder
        rec = Recorder({str(path)!r}, chunked=False)
        for k in range(500):
            rec.record("ns/agent/1/estimate" if k % 2 else "ns/agent/1/cmd", bytes([k % 256]) * (k + 1))
        print("written", flush=True)
        sys.stdin.read()  # killed here, before close()
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "written"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
    reader = read_recording(path)
    got = list(reader)
    assert reader.truncated  # no footer
    assert [len(m.payload) for m in got] == list(range(1, 501))  # every message, none cut


def test_merge_orders_by_log_time_keeps_bytes_and_metadata_and_says_a_cut_record(tmp_path: Path) -> None:
    a, b = Recorder(tmp_path / "world.mcap", chunked=False), Recorder(tmp_path / "agent-1.mcap", chunked=False)
    for t in range(10):
        (a if t % 3 else b).record(f"ns/k{t % 2}", msgpack.packb(t), log_time_ns=1_000 + t)
    a.add_metadata("counters", {"report": '"ok"'})
    a.close()
    b._file.flush()  # b is left open: a process killed before its footer
    merged = merge_records([tmp_path / "world.mcap", tmp_path / "agent-1.mcap"], tmp_path / "recording.mcap")
    assert [(m.path.name, m.messages, m.truncated) for m in merged] == [
        ("world.mcap", 6, False), ("agent-1.mcap", 4, True)]
    reader = read_recording(tmp_path / "recording.mcap")
    out = list(reader)
    assert [msgpack.unpackb(m.payload) for m in out] == list(range(10))
    assert [m.log_time_ns for m in out] == list(range(1_000, 1_010))
    assert {m.key for m in out} == {"ns/k0", "ns/k1"} and not reader.truncated
    assert reader.metadata == [("counters/world", {"report": '"ok"'})]
    b.close()


def test_merge_dir_records_copies_extra_files_in_and_names_the_cut_ones(tmp_path: Path) -> None:
    (tmp_path / "records").mkdir()
    with Recorder(tmp_path / "records" / "world.mcap", chunked=False) as rec:
        rec.record("ns/world/tick", b"\x01")
    far = tmp_path / "elsewhere"
    far.mkdir()
    cut = Recorder(far / "agent-2.mcap", chunked=False)
    cut.record("ns/agent/2/estimate", b"\x02")
    cut._file.flush()
    lines = merge_dir_records(tmp_path, [far / "agent-2.mcap"])
    assert len(lines) == 1 and lines[0].startswith("agent-2.mcap was cut short"), lines
    assert sorted(m.key for m in read_recording(tmp_path / "recording.mcap")) == ["ns/agent/2/estimate",
                                                                                 "ns/world/tick"]
    cut.close()


def test_merge_dir_records_refuses_a_file_that_is_no_mcap_or_would_overwrite_a_record(tmp_path: Path) -> None:
    """Nothing is lost to a wrong FILE: every one is checked before any is copied, and none replaces a record."""
    records = tmp_path / "records"
    records.mkdir()
    with Recorder(records / "agent-9.mcap", chunked=False) as rec:
        rec.record("ns/agent/9/estimate", b"\x09")
    before = (records / "agent-9.mcap").read_bytes()
    far = tmp_path / "elsewhere"
    far.mkdir()
    with Recorder(far / "world.mcap", chunked=False) as rec:
        rec.record("ns/world/tick", b"\x01")
    (far / "agent-9.mcap").write_bytes(b"garbage, not an MCAP file")
    with pytest.raises(OutDirError, match=r"agent-9.mcap: not an MCAP file"):
        merge_dir_records(tmp_path, [far / "world.mcap", far / "agent-9.mcap"])
    assert (records / "agent-9.mcap").read_bytes() == before and not (records / "world.mcap").exists()
    with Recorder(far / "agent-9.mcap", chunked=False) as rec:  # a valid record of another run, same name
        rec.record("ns/agent/9/estimate", b"\x99")
    with pytest.raises(OutDirError, match=r"exists and differs .* never overwritten"):
        merge_dir_records(tmp_path, [far / "agent-9.mcap"])
    assert (records / "agent-9.mcap").read_bytes() == before and not (tmp_path / "recording.mcap").exists()
    (far / "agent-9.mcap").write_bytes(before)  # the same record copied again: merged as before
    merge_dir_records(tmp_path, [far / "world.mcap", far / "agent-9.mcap"])
    assert sorted(m.payload for m in read_recording(tmp_path / "recording.mcap")) == [b"\x01", b"\x09"]


@pytest.mark.timeout(60)
def test_a_chunk_whose_answer_is_lost_is_asked_for_again_from_where_the_copy_got(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A lossy link (20 % loss on a robot's container) loses a reply now and then: the fetch asks for that
    chunk again, within its wait, instead of giving the record up (which left a run's estimation error
    reported from four robots of five)."""
    import bus.records as records_mod

    monkeypatch.setattr(records_mod, "CHUNK_QUERY_S", 0.3)
    ns = unique_ns("r")
    where, dest = tmp_path / "robot-host", tmp_path / "run" / "records"
    rec = open_record(where, "agent/2")
    payload = bytes(range(256)) * 16
    for _ in range((3 * CHUNK_BYTES) // len(payload)):  # several chunks
        rec.record(keys.estimate_key(ns, 2), payload)
    rec.close()
    server = RecordServer(where, "agent/2", ns)
    server.set_open(False)
    asked: list[str] = []

    def lossy(query: object) -> None:  # the first answer to each chunk is lost; listings always come
        selector = str(query.selector)  # type: ignore[attr-defined]
        if "offset=" in selector and selector not in asked:
            asked.append(selector)
            return
        server.on_query(query)  # type: ignore[arg-type]

    said: list[str] = []
    endpoint = local_endpoint(free_tcp_port())
    with open_session(NetOptions(namespace=ns, listen=(endpoint,))) as robot, \
            open_session(NetOptions(namespace=ns, connect=(endpoint,))) as orch:
        q = robot.declare_queryable(server.key, lossy)
        got, why = fetch_record(orch, ns, "agent/2", dest, wait=20, say=said.append)
        q.undeclare()
    assert why is None, why
    assert [p.read_bytes() for p in got] == [(where / "agent-2.mcap").read_bytes()]
    assert len(asked) >= 2  # each chunk's first ask went unanswered, and was asked again

    def deaf(query: object) -> None:  # no chunk is ever answered (listings are): where the copy got is byte 0,
        if "offset=" not in str(query.selector):  # type: ignore[attr-defined]  # whatever the machine's speed
            server.on_query(query)  # type: ignore[arg-type]

    with pytest.MonkeyPatch.context() as quiet:  # with too short a wait it still gives up, and says where
        quiet.setattr(records_mod, "CHUNK_QUERY_S", 0.3)
        (dest / "agent-2.mcap").unlink()
        with open_session(NetOptions(namespace=ns, listen=(endpoint,))) as robot, \
                open_session(NetOptions(namespace=ns, connect=(endpoint,))) as orch:
            q = robot.declare_queryable(server.key, deaf)
            got, why = fetch_record(orch, ns, "agent/2", dest, wait=0.1)
            q.undeclare()
    assert got == [] and why is not None and why.startswith("agent-2.mcap stopped at byte 0 of"), why


@pytest.mark.timeout(60)
def test_a_record_is_fetched_over_zenoh_in_chunks_once_closed(tmp_path: Path) -> None:
    ns = unique_ns("r")
    where, dest = tmp_path / "robot-host", tmp_path / "run" / "records"
    first = open_record(where, "agent/2")  # an earlier life, killed
    first.record("x", b"a")
    first._file.flush()
    rec = open_record(where, "agent/2")
    payload = bytes(range(256)) * 16
    for _ in range((3 * CHUNK_BYTES) // len(payload)):  # more than two chunks
        rec.record(keys.estimate_key(ns, 2), payload)
    server = RecordServer(where, "agent/2", ns)
    endpoint = local_endpoint(free_tcp_port())
    with open_session(NetOptions(namespace=ns, listen=(endpoint,))) as robot, \
            open_session(NetOptions(namespace=ns, connect=(endpoint,))) as orch:
        q = robot.declare_queryable(server.key, server.on_query)
        # still open: the fetcher waits, then takes what there is and says so
        got, why = fetch_record(orch, ns, "agent/2", dest, wait=0.5)
        assert why == "its record was still open (cut where it was)", why
        assert [p.name for p in got] == ["agent-2.mcap", "agent-2.1.mcap"]
        closer = threading.Timer(0.5, lambda: (rec.close(), server.set_open(False)))
        closer.start()
        got, why = fetch_record(orch, ns, "agent/2", dest, wait=10)
        closer.join()
        assert why is None, why
        assert [p.read_bytes() for p in got] == [(where / n).read_bytes() for n in ("agent-2.mcap", "agent-2.1.mcap")]
        # a name that is not one of the role's lives is not served (no path out of the directory)
        assert not [r for r in orch.get(f"{server.key}?file=../secret;offset=0", timeout=1.0) if r.ok is not None]
        got, why = fetch_record(orch, ns, "world", dest, wait=0.3)  # nobody serves it
        assert got == [] and why == "no answer"
        q.undeclare()
    assert sum(1 for _ in read_recording(dest / "agent-2.1.mcap")) == (3 * CHUNK_BYTES) // len(payload)


@pytest.mark.beside
@pytest.mark.e2e
@pytest.mark.timeout(240)
def test_the_merged_recording_of_a_lockstep_run_holds_what_a_central_recorder_heard(tmp_path: Path) -> None:
    """Fault-free lockstep paper run; a peer of the test records <ns>/** as the orchestrator used to."""
    ns = unique_ns("r")
    central = tmp_path / "central.mcap"
    with listening_peer(ns) as (session, endpoint):
        zrec = ZenohRecorder(session, keys.all_key(ns), Recorder(central), channel="fifo")
        zrec.start()
        try:
            r = run_cli(run_args("paper", tmp_path / "run", namespace=ns, connect=[endpoint]), timeout=200)
            assert r.returncode == 0, r.stderr[-3000:]
        finally:
            zrec.stop()

    def by_channel(path: Path) -> dict[str, list[bytes]]:
        got: dict[str, list[bytes]] = defaultdict(list)
        for m in read_recording(path):
            got[m.key].append(m.payload)
        return got

    want, merged = by_channel(central), by_channel(tmp_path / "run" / "recording.mcap")
    assert set(merged) == set(want), set(merged) ^ set(want)
    for key in want:
        assert len(merged[key]) == len(want[key]), (key, len(merged[key]), len(want[key]))
        assert merged[key] == want[key], key  # byte-identical, in the order they were put
    assert sum(map(len, want.values())) > 10_000


@pytest.mark.timeout(30)
def test_the_thin_feed_takes_only_the_keys_wanted_and_keeps_the_newest() -> None:
    from bus.feed import LatestFeed

    ns = unique_ns("r")
    endpoint = local_endpoint(free_tcp_port())
    with open_session(NetOptions(namespace=ns, listen=(endpoint,))) as pub_side, \
            open_session(NetOptions(namespace=ns, connect=(endpoint,))) as orch:
        feed = LatestFeed(orch)
        a, b, c = f"{ns}/a", f"{ns}/b", f"{ns}/c"
        feed.want([a, c], True)
        pubs = {k: pub_side.declare_publisher(k) for k in (a, b, c)}
        wait_for = time.monotonic() + 10
        while (feed.latest(a) != b"\x05" or feed.latest(c) is None) and time.monotonic() < wait_for:
            for k in range(1, 6):  # until the subscriptions are known on the publishing side
                pubs[a].put(bytes([k]))
                pubs[b].put(bytes([k]))
            pubs[c].put(b"\x00")
            time.sleep(0.02)
        assert feed.latest(a) == b"\x05" and feed.latest(b) is None  # b was never wanted
        first = feed.latest(a)
        assert feed.latest(a) is first  # nothing new: the same object (the live view compares identity)
        feed.want([a], False)
        pubs[a].put(b"\x09")
        pubs[c].put(b"\x0a")  # after it on the same link: once c's arrived, a's would have too
        wait_until(lambda: feed.latest(c) == b"\x0a", 10.0, interval=0.01, what="the marker on c")
        assert feed.latest(a) == b"\x05" and not feed.subscribed(a)  # dropped: keeps its newest
        feed.note(b, b"\x07")
        assert feed.latest(b) == b"\x07"
        feed.close()
        for p in pubs.values():
            p.undeclare()
