"""server/follower.py against real shared-memory streams (StreamWriter, the controller's own
writer class): attach, a last read of a segment that went away, reattach to the next
controller's, refusals, and the offline reason."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from controller.stream import StreamNotFoundError, StreamReader, StreamWriter, stream_name
from controller.wire import empty_records
from server.follower import StreamFollower


@pytest.fixture
def name(tmp_path: Path) -> Iterator[str]:
    yield stream_name(tmp_path / "data")


def records(first_seq: int, n: int) -> np.ndarray:
    rec = empty_records(n)
    rec["seq"] = np.arange(first_seq, first_seq + n)
    return rec


def seqs(reader: StreamReader) -> list[int]:
    return [int(s) for s in reader.read().records["seq"]]


def test_no_stream_is_retried_every_retry_s(name: str) -> None:
    follower = StreamFollower(name, retry_s=10.0)
    step = follower.poll(100.0)
    assert not step.attached and follower.reader is None
    assert isinstance(follower.error, StreamNotFoundError) and "no stream" in follower.reason
    with StreamWriter(name, capacity=64, event_capacity=64) as writer:
        writer.write_many(records(0, 3))
        assert not follower.poll(105.0).attached  # not yet time to look again
        assert follower.poll(110.0).attached and follower.error is None
        assert follower.reader is not None and seqs(follower.reader) == [0, 1, 2]  # oldest
        assert follower.online and follower.attaches == 1
        follower.close()


def test_reattaches_to_the_next_controller_after_a_last_read(name: str) -> None:
    first = StreamWriter(name, capacity=64, event_capacity=64)
    first.write_many(records(0, 5))
    follower = StreamFollower(name)
    assert follower.poll(0.0).attached
    assert follower.reader is not None and seqs(follower.reader) == [0, 1, 2, 3, 4]
    first.write_many(records(5, 2))  # written after the last poll, before the controller stops
    first.close()
    last: list[list[int]] = []
    step = follower.poll(1.0, last_read=lambda r: last.append(seqs(r)))
    assert step.detached and not step.attached  # nothing to attach to yet
    assert last == [[5, 6]] and follower.reader is None
    assert "no stream segment" in follower.reason  # why it is not attached now
    with StreamWriter(name, capacity=64, event_capacity=64) as second:
        second.write_many(records(100, 3))
        step = follower.poll(1.0 + follower.retry_s)
        assert step.attached and not step.detached and follower.attaches == 2
        assert follower.reader is not None and seqs(follower.reader) == [100, 101, 102]
        follower.close()


def test_a_replaced_segment_is_left_for_the_new_one_in_one_poll(name: str) -> None:
    first = StreamWriter(name, capacity=64, event_capacity=64)
    first.write_many(records(0, 2))
    follower = StreamFollower(name)
    follower.poll(0.0)
    first.close()
    with StreamWriter(name, capacity=64, event_capacity=64) as second:
        second.write_many(records(50, 1))
        step = follower.poll(0.5)  # the old one went away and the new one is there already
        assert step.detached and step.attached
        assert follower.reader is not None and seqs(follower.reader) == [50]
        follower.close()


def test_a_refused_segment_is_closed_and_asked_about_again(name: str) -> None:
    asked: list[int] = []
    answer = [False]

    def accept(reader: StreamReader) -> bool:
        asked.append(reader.header.writer_pid)
        return answer[0]

    with StreamWriter(name, capacity=64, event_capacity=64) as writer:
        writer.write_many(records(0, 1))
        follower = StreamFollower(name, retry_s=1.0, accept=accept)
        assert not follower.poll(0.0).attached and follower.reader is None
        assert "no live writer" in follower.reason and len(asked) == 1
        assert not follower.poll(0.5).attached and len(asked) == 1  # waits retry_s
        answer[0] = True
        assert follower.poll(1.0).attached and len(asked) == 2
        follower.close()


def test_offline_when_the_heartbeat_stops(name: str) -> None:
    with StreamWriter(name, capacity=64, event_capacity=64) as writer:
        writer.write_many(records(0, 1))
        follower = StreamFollower(name, alive_timeout_s=0.05)
        follower.poll(0.0)
        assert follower.online
        time.sleep(0.15)
        assert not follower.online and "no heartbeat" in follower.reason
        writer.beat()
        assert follower.online
        assert follower.detach("done") and not follower.detach("again")
        assert not follower.online
