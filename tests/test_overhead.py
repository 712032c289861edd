"""The per-period path's bookkeeping, kept cheap, says what it said before (issue 30, the runtime's own cost).

Unit tests, no Zenoh session: the newest step a :class:`bus.mailbox.StepBuffer` keeps as values come (it was a
pass over the window each period, for each neighbour), the mailbox's queues made once per source, and the
wait's readiness over several sources.
"""

from __future__ import annotations

import random
import threading
from pathlib import Path

import pytest

from bus.mailbox import Mailbox, Message, StepBuffer, _Wake
from bus.recording import Recorder, RecorderClosedError, read_recording


def _reference_latest_step(items: dict[int, object]) -> int:
    return max(items)


def test_step_buffer_newest_follows_every_put_and_prune_as_max_did() -> None:
    box = StepBuffer(ahead=3, keep=4)
    current = 0
    # in order, out of order, repeated, far behind (pruned at once), refused ahead
    for step, now in [(0, 0), (1, 0), (3, 1), (2, 1), (2, 1), (4, 2), (9, 2), (5, 3), (6, 4), (7, 5), (8, 6),
                      (1, 6), (12, 9), (13, 10), (30, 28), (29, 28), (31, 30)]:
        current = now
        stored = box.put(step, f"v{step}", current)
        assert stored == (step <= current + 3)
        assert box.latest_step() == _reference_latest_step(box.items)
        assert box.latest() == box.items[max(box.items)]


def test_step_buffer_whose_newest_is_pruned_is_empty_until_the_next_put() -> None:
    box = StepBuffer(ahead=1, keep=1)  # pruned once it holds more than 3
    box.put(5, "a", 5)
    box.put(6, "b", 5)
    box.put(4, "c", 5)
    assert box.latest_step() == 6
    box.put(10, "d", 10)  # prunes below 9: only 10 is left
    assert sorted(box.items) == [10] and box.latest_step() == 10 and box.latest() == "d"
    box.put(1, "e", 40)
    box.put(2, "f", 40)
    assert box.latest_step() == 10
    box.put(3, "g", 40)  # prunes below 39: the newest (10) goes with the rest
    assert not box and box.newest is None
    with pytest.raises(ValueError):
        box.latest_step()
    with pytest.raises(ValueError):
        box.latest()
    box.put(41, "i", 40)
    assert box.latest_step() == 41 and box.latest() == "i"


def test_step_buffer_newest_is_max_of_what_it_holds_on_random_traffic() -> None:
    rng = random.Random(7)
    for keep in (1, 2, 26):
        box = StepBuffer(ahead=8, keep=keep)
        current = 0
        for _ in range(3000):
            current += rng.choice((0, 0, 1, 1, 2, 30))
            box.put(current + rng.randint(-40, 10), rng.random(), current)
            if box:
                assert box.latest_step() == max(box.items)
            else:
                assert box.newest is None


def test_an_empty_step_buffer_raises_as_max_of_nothing_did() -> None:
    box = StepBuffer(ahead=2)
    assert not box
    with pytest.raises(ValueError):
        box.latest_step()


def test_mailbox_makes_one_queue_per_source_and_keeps_it() -> None:
    box = Mailbox(depth=4)
    q = box._queue("pose")
    assert box._queue("pose") is q
    box.handler("pose", 100)
    assert box._queue("pose") is q and list(box._queues) == ["pose"]


def test_mailbox_wait_wants_every_source_counted() -> None:
    box = Mailbox(depth=8)
    qa, qb = box._queue("a"), box._queue("b")
    qa.append(Message("a", b"1", 1, None))
    assert not box.wait(0.0, {"a": 1, "b": 1})
    qb.append(Message("b", b"2", 2, None))
    assert box.wait(0.0, {"a": 1, "b": 1})
    assert not box.wait(0.0, {"a": 2, "b": 1})
    qa.append(Message("a", b"3", 3, None))
    assert box.wait(0.0, {"a": 2, "b": 1})
    assert [m.payload for m in box.drain()] == [b"1", b"2", b"3"]


def test_mailbox_wait_is_woken_once_the_last_wanted_message_is_queued() -> None:
    box = Mailbox(depth=8)
    qa = box._queue("a")
    woke = threading.Event()

    def waiter() -> None:
        if box.wait(5.0, {"a": 2}):
            woke.set()

    t = threading.Thread(target=waiter)
    t.start()
    qa.append(Message("a", b"1", 1, None))
    while box._ready is None and t.is_alive():  # armed
        threading.Event().wait(0.001)
    ready = box._ready
    assert ready is not None and not ready()
    qa.append(Message("a", b"2", 2, None))
    assert ready()
    box.poke()
    t.join(5.0)
    assert woke.is_set()


def test_recorder_append_writes_what_record_writes(tmp_path: Path) -> None:
    """A process's own puts go through Recorder.append (no argument checks): the same messages, channels and
    sequence numbers as Recorder.record, each handed to the OS with its burst's last one, and readable after a
    kill (no footer) as before."""
    msgs = [("ns/agent/1/cmd", b"\x01" * 30, False), ("ns/agent/1/estimate", b"\x02" * 300, True),
            ("ns/agent/1/cmd", b"\x03" * 31, False), ("ns/agent/1/estimate", b"\x04" * 301, True)] * 3
    a, b = Recorder(tmp_path / "a.mcap", chunked=False), Recorder(tmp_path / "b.mcap", chunked=False)
    for key, payload, flush in msgs:
        a.record(key, payload, flush=flush)
        b.append(key, payload, flush=flush)
        assert a.flushed_count == b.flushed_count and a.message_count == b.message_count
    cut = (tmp_path / "b.mcap").read_bytes()  # what a SIGKILL leaves: every burst, no footer
    (tmp_path / "b-cut.mcap").write_bytes(cut)
    a.close()
    b.close()
    for other in ("b.mcap", "b-cut.mcap"):
        with read_recording(tmp_path / "a.mcap") as ra, read_recording(tmp_path / other) as rb:
            got_a, got_b = list(ra), list(rb)
        assert [(m.key, m.payload) for m in got_a] == [(m.key, m.payload) for m in got_b] == [
            (k, p) for k, p, _ in msgs]
    b2 = Recorder(tmp_path / "c.mcap", chunked=False)
    b2.close()
    with pytest.raises(RecorderClosedError):
        b2.append("ns/x", b"1")


def test_the_mailbox_wake_flag_behaves_as_the_event_it_replaces() -> None:
    """set / clear / wait on one waiting thread, as threading.Event did for the mailbox (its wait consumes the
    flag, which the mailbox clears before every wait anyway)."""
    wake = _Wake()
    assert not wake.wait(0.0)
    wake.set()
    wake.set()  # set twice: still one flag
    assert wake.wait(0.0)
    assert not wake.wait(0.01)
    wake.set()
    wake.clear()
    assert not wake.wait(0.0)
    wake.clear()  # clearing a clear flag is harmless
    assert not wake.wait(0.0)
    setter = threading.Timer(0.05, wake.set)
    setter.start()
    assert wake.wait(5.0)  # set by another thread while it waits
    setter.join()
