"""What the operator console hears of sessions and trials: a SessionMessage or TrialMessage
after every change, and the station's active session and trial for its state stream."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from server.messages import ServerMessage, SessionMessage, TrialMessage
from server.schemas import SessionDetail, SessionPublic, TrialPublic
from server.views import (
    active_session,
    active_trial,
    find_session,
    find_trial,
    is_latest,
    session_detail,
    session_public,
    trial_public,
)


class ConsoleFeed:
    """Publishes changes (`notify`, any thread) and keeps `summary` up to date."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        station: str,
        notify: Callable[[ServerMessage], None] = lambda message: None,
    ) -> None:
        self.sessions = sessions
        self.station = station
        self.notify = notify
        self.summary: dict[str, Any] = {"session": None, "trial": None}
        """The active session and trial, JSON-ready (the console's State)."""

    def trial(self, trial_id: int) -> TrialPublic:
        with self.sessions() as s:
            trial = find_trial(s, trial_id)
            return trial_public(trial, is_latest(s, trial))

    def session(self, session_id: int) -> SessionDetail:
        with self.sessions() as s:
            return session_detail(find_session(s, session_id))

    def trial_changed(self, trial_id: int) -> TrialPublic:
        """The trial as it is now, told to the console."""
        trial = self.trial(trial_id)
        self.notify(TrialMessage(trial=trial))
        self.refresh()
        return trial

    def session_changed(self, session_id: int) -> SessionDetail:
        """The session as it is now, told to the console (without its trials)."""
        detail = self.session(session_id)
        public = SessionPublic.model_validate(detail.model_dump(exclude={"trials"}))
        self.notify(SessionMessage(session=public))
        self.refresh()
        return detail

    def refresh(self) -> None:
        with self.sessions() as s:
            session = active_session(s, self.station)
            trial = active_trial(s, self.station)
            self.summary = {
                "session": session_public(session).model_dump(mode="json") if session else None,
                "trial": trial_public(trial, True).model_dump(mode="json") if trial else None,
            }
