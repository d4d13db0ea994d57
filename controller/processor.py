"""Subtask processor (paper Sec. 2.4): raw labels in, the processed label out.

1. Voting buffer: the verdict is the most frequent of the last `vote` raw labels (30 cycles =
   60 ms at 500 Hz); a tie keeps the current verdict. Removes momentary misclassifications.
2. Secondary buffer: once the processed label changes it holds for at least `hold` cycles
   (1 s). Stops an Idle/Driving flicker while the hand closes on the handle from bouncing the
   label back. It adds no delay to a change, only a minimum time between changes.

Batched: raw labels of shape (B,), one processor state per row.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from controller.subtask import IDLE, N_CLASSES
from controller.xp import VECTOR, Bits, Namespace, Value

VOTE_CYCLES_500HZ = 30
HOLD_S = 1.0


def cycles(seconds: float, rate_hz: float) -> int:
    """A duration in whole cycles (at least 1)."""
    return max(1, int(round(seconds * rate_hz)))


class _Votes:
    """The last `vote` raw labels of each row and how many of each class they hold.

    VECTOR: a (B, vote) ring and (B, 3) counts; SCALAR: a list and three counts.
    """

    def __init__(self, batch: int, vote: int, xp: Namespace) -> None:
        self.scalar = xp.scalar
        self.vote = vote
        self._k = 0
        self._rows = np.arange(batch)
        if self.scalar:
            self._ring: Any = [IDLE] * vote
            self.counts: Any = [0] * N_CLASSES
            self.counts[IDLE] = vote
        else:
            self._ring = np.full((batch, vote), IDLE, dtype=np.int8)
            self.counts = np.zeros((batch, N_CLASSES), dtype=np.int32)
            self.counts[:, IDLE] = vote

    def push(self, raw: Any) -> None:
        k = self._k
        if self.scalar:
            self.counts[self._ring[k]] -= 1
            self.counts[raw] += 1
            self._ring[k] = raw
        else:
            rows = self._rows
            self.counts[rows, self._ring[:, k]] -= 1
            self.counts[rows, raw] += 1
            self._ring[:, k] = raw
        self._k = k + 1 if k + 1 < self.vote else 0

    def count(self, label: Any) -> Any:
        return self.counts[label] if self.scalar else self.counts[self._rows, label]

    def best(self) -> Any:
        return max(self.counts) if self.scalar else self.counts.max(axis=1)

    def first_best(self) -> Any:
        """The lowest class code among the most frequent."""
        if self.scalar:
            return self.counts.index(max(self.counts))
        return np.argmax(self.counts, axis=1).astype(np.int8)

    def reset(self, rows: Any, label: int) -> None:
        if self.scalar:
            self._ring = [label] * self.vote
            self.counts = [0] * N_CLASSES
            self.counts[label] = self.vote
        else:
            self._ring[rows] = label
            self.counts[rows] = 0
            self.counts[rows, label] = self.vote


class SubtaskProcessor:
    def __init__(
        self, batch: int, vote: int = VOTE_CYCLES_500HZ, hold: int = 500, xp: Namespace = VECTOR
    ) -> None:
        if vote < 1 or hold < 0:
            raise ValueError(f"processor needs vote >= 1 and hold >= 0 cycles, got {vote}, {hold}")
        self.xp = xp
        self.batch = batch
        self.vote, self.hold = int(vote), int(hold)
        self._votes = _Votes(batch, self.vote, xp)
        self.verdict: Bits = xp.full(batch, IDLE, np.int8)
        self.label: Bits = xp.full(batch, IDLE, np.int8)
        self._since: Value = xp.full(batch, self.hold, np.int64)  # cycles since last change

    @classmethod
    def for_rate(
        cls,
        batch: int,
        rate_hz: float,
        vote_s: float = 0.06,
        hold_s: float = HOLD_S,
        xp: Namespace = VECTOR,
    ) -> SubtaskProcessor:
        """Lengths given in seconds (the paper's 30 cycles at 500 Hz = 60 ms)."""
        return cls(batch, vote=cycles(vote_s, rate_hz), hold=cycles(hold_s, rate_hz), xp=xp)

    def step(self, raw: Value) -> Value:
        """Raw labels (B,) (codes; negative = no valid label: the verdict's class is voted)."""
        xp = self.xp
        raw = xp.where(raw < 0, self.verdict, raw)
        votes = self._votes
        votes.push(raw)
        # A raw label equal to the verdict cannot dethrone it (its count only grew): skip.
        if not xp.all(raw == self.verdict):
            best = votes.best()
            keeps = votes.count(self.verdict) == best
            latest_wins = votes.count(raw) == best
            choice = xp.where(latest_wins, raw, votes.first_best())
            self.verdict = xp.where(keeps, self.verdict, choice)
        self._since = self._since + 1
        change = (self.verdict != self.label) & (self._since >= self.hold)
        if xp.any(change):
            self.label = xp.where(change, self.verdict, self.label)
            self._since = xp.where(change, 0, self._since)
        return self.label

    def reset(self, rows: np.ndarray | slice = slice(None), label: int = IDLE) -> None:
        """Rows start over with a buffer full of `label` (a new trial starts Idle)."""
        xp = self.xp
        self._votes.reset(rows, label)
        for r in np.atleast_1d(np.arange(self.batch)[rows]):
            self.verdict = xp.put(self.verdict, int(r), label)
            self.label = xp.put(self.label, int(r), label)
            self._since = xp.put(self._since, int(r), self.hold)
