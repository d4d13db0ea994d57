"""Which participant, session, slot and condition a trial id belongs to (the marker text).

    contexts = TrialContexts(sessionmaker)
    contexts.get(12)     # TrialContext(participant="P01", session_id=3, slot=0, ...) or None

The controller's trial id is the database trial id. A trial's row exists before it is armed,
so the first lookup (at its arm marker) finds it; each trial is looked up once.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Final

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from server.models import Participant, StudySession, Trial

log = logging.getLogger("phrilab.server.lsl")

CACHED: Final = 256
"""Trials remembered; older ones are looked up again if they come back."""


@dataclass(frozen=True)
class TrialContext:
    """Where a trial belongs."""

    participant: str
    """The participant's pseudonymous code."""
    session_id: int
    slot: int
    """The trial's slot in its session, 0-based."""
    attempt: int
    """1 for the first attempt at the slot, 2 for its redo, ..."""
    condition: str
    """The condition's name (C1, ...)."""


class TrialContexts:
    """Trial id -> TrialContext from the station's database, cached. None for an id the
    database does not have (a benchmark's, or one armed by hand) or while it cannot be read."""

    def __init__(self, sessions: sessionmaker[Session] | None) -> None:
        self.sessions = sessions
        self._known: dict[int, TrialContext | None] = {}

    def get(self, trial_id: int) -> TrialContext | None:
        if trial_id <= 0 or self.sessions is None:
            return None
        if trial_id in self._known:
            return self._known[trial_id]
        query = (
            select(
                Participant.code,
                Trial.session_id,
                Trial.slot,
                Trial.attempt,
                Trial.condition_name,
            )
            .join(StudySession, Trial.session_id == StudySession.id)
            .join(Participant, StudySession.participant_id == Participant.id)
            .where(Trial.id == trial_id)
        )
        try:
            with self.sessions() as s:
                row = s.execute(query).first()
        except SQLAlchemyError as exc:  # a marker without its context beats no marker
            log.warning("LSL markers: trial %d not looked up: %s", trial_id, exc)
            return None
        found = TrialContext(*row) if row is not None else None
        if len(self._known) >= CACHED:
            self._known.pop(next(iter(self._known)))
        self._known[trial_id] = found
        return found
