"""What the reader thread and the API threads hand the writer thread, in one queue.

Each item is applied whole, in order; an item whose application raised can be applied again
(its samples stay pending, a finish that already happened is a no-op).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, TypedDict

import numpy as np

from controller.wire import PHASE
from server.models import EventKind, TrialStatus

STATUS_OF_PHASE = {
    PHASE.DONE: TrialStatus.COMPLETED,
    PHASE.ABORTED: TrialStatus.ABORTED,
    PHASE.FAULTED: TrialStatus.FAULTED,
}
"""The status a trial finishes with, by the phase of its last record."""


class EventRow(TypedDict):
    """One row of the events table, as `insert(Event)` takes it."""

    trial_id: int | None
    session_id: int | None
    seq: int | None
    t_s: float | None
    """Controller clock, s (None for the server's own events)."""
    wall_time: datetime
    kind: EventKind
    code: int | None
    value: float | None
    text: str | None
    details: dict[str, Any] | None


def event_row(
    kind: EventKind,
    text: str | None,
    *,
    trial_id: int | None = None,
    session_id: int | None = None,
    seq: int | None = None,
    t_s: float | None = None,
    code: int | None = None,
    value: float | None = None,
    details: dict[str, Any] | None = None,
) -> EventRow:
    """An events-table row stamped now."""
    return EventRow(
        trial_id=trial_id,
        session_id=session_id,
        seq=seq,
        t_s=t_s,
        wall_time=datetime.now(UTC),
        kind=kind,
        code=code,
        value=value,
        text=text,
        details=details,
    )


@dataclass(frozen=True)
class Records:
    """Records of an open trial, in seq order (RECORD_DTYPE)."""

    trial_id: int
    records: np.ndarray


@dataclass(frozen=True)
class StoreEvent:
    row: EventRow


@dataclass(frozen=True)
class OpenTrial:
    """A trial is about to be armed: its records will come."""

    trial_id: int
    session_id: int | None


@dataclass(frozen=True)
class DiscardTrial:
    """The arm failed: nothing of this trial will come."""

    trial_id: int


@dataclass(frozen=True)
class MarkRunning:
    """The trial's records show Driving or later: armed -> running."""

    trial_id: int


@dataclass(frozen=True)
class FinishTrial:
    """Store what is pending, then finish the trial with this status."""

    trial_id: int
    status: TrialStatus
    reason: str
    from_log: bool = False
    """The controller will send no more (it died, or does not run the trial): take the
    trial's last records from its trial log too."""


@dataclass(frozen=True)
class Sync:
    """Write everything queued before this, then set `done`."""

    done: threading.Event = field(default_factory=threading.Event)


@dataclass(frozen=True)
class Stop:
    """Write everything queued, then end the writer thread."""


WorkItem = Records | StoreEvent | OpenTrial | DiscardTrial | MarkRunning | FinishTrial | Sync | Stop
