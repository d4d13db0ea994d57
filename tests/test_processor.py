"""Subtask processor (controller/processor.py): voting buffer, then secondary buffer.

The reference is a plain-Python processor written here from the paper's description (a deque
of the last `vote` raw labels and a Counter; the hold counted in cycles).
"""

from __future__ import annotations

from collections import Counter, deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.processor import SubtaskProcessor, cycles
from controller.subtask import CONTACT, DRIVING, IDLE

ID, DR, CO = IDLE, DRIVING, CONTACT


def reference(raw: list[int], vote: int, hold: int, initial: int = IDLE) -> list[int]:
    """Processed labels for one row. Ties keep the verdict; between two other classes tied for
    most frequent, the newest raw label wins if it is one of them, else the lower code."""
    buf: deque[int] = deque([initial] * vote, maxlen=vote)
    verdict = label = initial
    since = hold
    out = []
    for r in raw:
        r = verdict if r < 0 else r  # no valid label: counts for the current verdict
        buf.append(r)
        counts = Counter(buf)
        best = max(counts.values())
        if counts[verdict] != best:
            verdict = r if counts[r] == best else min(c for c in (ID, DR, CO) if counts[c] == best)
        since += 1
        if verdict != label and since >= hold:
            label, since = verdict, 0
        out.append(label)
    return out


def run(raw: list[int], vote: int = 30, hold: int = 500) -> list[int]:
    p = SubtaskProcessor(1, vote=vote, hold=hold)
    return [int(p.step(np.array([r], dtype=np.int8))[0]) for r in raw]


def changes(labels: list[int]) -> list[int]:
    return [k for k in range(1, len(labels)) if labels[k] != labels[k - 1]]


def test_momentary_misclassification_is_removed() -> None:
    """Paper Fig. 5a: a short Driving blip long before Driving, a short Idle at Contact onset."""
    raw = [ID] * 300 + [DR] * 12 + [ID] * 300 + [DR] * 600 + [CO] * 100 + [ID] * 10 + [CO] * 600
    out = run(raw)
    assert out[:612] == [ID] * 612  # the blip never reaches the verdict
    assert set(out[612 + 300 + 600 + 100 :]) == {CO}  # the Idle dip at Contact onset is voted out
    assert [out[k] for k in changes(out)] == [DR, CO]


def test_flicker_while_grasping_does_not_bounce_back() -> None:
    """Paper Fig. 5b: Driving detected, then Idle for longer than the voting buffer while the
    hand closes on the handle, then Driving for good: the label stays Driving."""
    raw = [ID] * 300 + [DR] * 40 + [ID] * 150 + [DR] * 1000
    out = run(raw)
    first = out.index(DR)
    assert first == 300 + 15  # 16th Driving vote: 16 of 30 beat 14 (15-15 keeps Idle)
    assert set(out[first:]) == {DR}
    # without the secondary buffer the verdict would have gone back to Idle
    assert ID in run(raw, hold=0)[first:]


def test_tie_keeps_the_current_verdict() -> None:
    # vote 4, hold 0: the label is the verdict.
    out = run([DR, DR, DR, ID, ID, DR, DR], vote=4, hold=0)
    # buffer (I = Idle, D = Driving) IIII -> IIID (I) -> IIDD tie (I) -> IDDD (D) -> DDDI (D)
    # -> DDII tie (D) -> DIID tie (D) -> IIDD tie (D)
    assert out == [ID, ID, DR, DR, DR, DR, DR]
    # three classes: verdict ID holds when it is among the most frequent
    out = run([DR, CO, ID, DR, CO], vote=6, hold=0)
    assert out == [ID] * 5  # last buffer I D C I D C: a three-way tie keeps Idle


def test_invalid_raw_labels_vote_for_the_verdict() -> None:
    out = run([DR] * 20 + [-1] * 40 + [ID] * 14, vote=30, hold=0)
    assert out[-1] == DR  # -1 counted as Driving, so 14 Idle votes are not enough


def test_label_change_latency_is_half_the_buffer() -> None:
    for vote in (4, 5, 30, 60):
        out = run([ID] * 10 + [DR] * vote, vote=vote, hold=0)
        assert out.index(DR) == 10 + vote // 2  # first strict majority


def test_hold_is_a_minimum_time_between_changes_not_a_delay() -> None:
    hold = 100
    raw = [DR] * 20 + [CO] * 40
    out = run(raw, vote=10, hold=hold)
    assert out.index(DR) == 5  # the first change is immediate (the label has been held long)
    assert CO not in out  # Contact's verdict arrives 40 cycles later: within the hold
    out = run(raw + [CO] * 100, vote=10, hold=hold)
    assert out.index(CO) == 5 + hold  # ... and is taken the moment the hold ends


@settings(max_examples=100, deadline=None)
@given(
    raw=st.lists(
        st.lists(st.sampled_from([ID, DR, CO, -1]), min_size=1, max_size=12).flatmap(
            lambda run_: st.integers(1, 40).map(lambda n: run_ * n)
        ),
        min_size=1,
        max_size=20,
    ),
    vote=st.integers(1, 12),
    hold=st.integers(0, 60),
)
def test_property_matches_reference_and_respects_the_hold(
    raw: list[list[int]], vote: int, hold: int
) -> None:
    seq = [r for chunk in raw for r in chunk]
    out = run(seq, vote=vote, hold=hold)
    assert out == reference(seq, vote, hold)
    ch = changes(out)
    assert all(b - a >= hold for a, b in zip(ch, ch[1:], strict=False))


def test_batched_rows_are_independent() -> None:
    rng = np.random.default_rng(4)
    batch, n, vote, hold = 6, 800, 9, 25
    blocks = rng.integers(-1, 3, size=(batch, n // 8))
    raw = np.repeat(blocks, 8, axis=1)  # runs of 8 so verdicts really change
    p = SubtaskProcessor(batch, vote=vote, hold=hold)
    got = np.array([p.step(raw[:, k].astype(np.int8)).copy() for k in range(n)]).T
    for r in range(batch):
        assert got[r].tolist() == reference(raw[r].tolist(), vote, hold)


def test_lengths_in_seconds() -> None:
    p = SubtaskProcessor.for_rate(2, 500.0)
    assert (p.vote, p.hold) == (30, 500)  # the paper: 30 cycles = 60 ms, 1 s
    p = SubtaskProcessor.for_rate(2, 1000.0)
    assert (p.vote, p.hold) == (60, 1000)
    p = SubtaskProcessor.for_rate(1, 500.0, vote_s=0.1, hold_s=0.5)
    assert (p.vote, p.hold) == (50, 250)
    assert cycles(0.0, 500.0) == 1 and cycles(0.0031, 1000.0) == 3


def test_reset_starts_rows_over() -> None:
    p = SubtaskProcessor(2, vote=4, hold=50)
    for _ in range(10):
        p.step(np.array([DR, CO], dtype=np.int8))
    assert p.label.tolist() == [DR, CO]
    p.reset(np.array([1]))
    assert p.label.tolist() == [DR, ID]
    out = p.step(np.array([DR, DR], dtype=np.int8))
    assert out.tolist() == [DR, ID]  # row 1's buffer is full of Idle again
    p.reset(slice(None), label=CO)
    assert p.label.tolist() == [CO, CO]


def test_rejects_bad_lengths() -> None:
    with pytest.raises(ValueError, match="vote >= 1"):
        SubtaskProcessor(1, vote=0)
    with pytest.raises(ValueError, match="hold >= 0"):
        SubtaskProcessor(1, hold=-1)
