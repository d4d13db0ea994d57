"""The session state machine of one station.

    planned -> running <-> paused -> completed | aborted

A session starts only with the participant's consent and when no other session runs on the
station; it pauses, completes or aborts only while no trial is armed or running; it completes
by itself once every slot has a completed, valid attempt. Every change is one transaction
with an `operator` event in it. State lives in the database only: after a restart the
service finds the station's running or paused session and carries on where it was.

Errors: NotFound (404), Conflict (409: the action does not fit the session's state),
InputError (422).
"""

from __future__ import annotations

import logging
import threading
from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from controller.errors import InputError
from controller.wire import TrialPhase
from server.console_feed import ConsoleFeed
from server.errors import Conflict, NotFound
from server.journal import operator_event
from server.models import (
    ACTIVE_SESSION,
    UNFINISHED_TRIAL,
    Event,
    EventKind,
    Participant,
    Protocol,
    SessionStatus,
    StudySession,
    Trial,
    TrialStatus,
    completed_participants,
)
from server.orders import make_order
from server.prompts import PromptHub
from server.schemas import SessionCreate, SessionDetail
from server.views import active_session, find_session, progress

log = logging.getLogger("phrilab.server.sessions")


class SessionService:
    """Sessions of one station. Methods block: call them from a threadpool.

    lock: the station's one lock over session and trial changes (shared with the trial
    service). simulated_default: whether a new session's participant is simulated unless
    the request says (the station's robot is the simulation).
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        station: str,
        lock: threading.RLock,
        prompts: PromptHub,
        feed: ConsoleFeed,
        simulated_default: bool = False,
    ) -> None:
        self.sessions = sessions
        self.station = station
        self.lock = lock
        self.prompts = prompts
        self.feed = feed
        self.simulated_default = simulated_default
        self.software_version_id: int | None = None
        self._active_session_id: int | None = None

    def restore(self) -> None:
        """Pick up the station's running or paused session (after a restart)."""
        with self.sessions() as s:
            session = active_session(s, self.station)
            self._active_session_id = session.id if session else None
            if session is not None:
                where = progress(session)
                slot = min(where["current_slot"], where["n_slots"] - 1)
                self.prompts.update(
                    cause="restore",
                    session_status=session.status.value,
                    trial_number=slot + 1,
                    n_trials=where["n_slots"],
                    target_depth_m=session.protocol.target_depth_m,
                )
                log.info(
                    "session %d (%s) is %s at slot %d of %d",
                    session.id,
                    session.participant.code,
                    session.status.value,
                    where["current_slot"],
                    where["n_slots"],
                )
        self.feed.refresh()

    def active_session_id(self) -> int | None:
        return self._active_session_id

    def get(self, session_id: int) -> SessionDetail:
        return self.feed.session(session_id)

    def create(self, body: SessionCreate) -> SessionDetail:
        """A planned session of a protocol with the participant's condition order and one
        pending trial per slot; the protocol is locked from now on."""
        if (body.participant_id is None) == (body.participant_code is None):
            raise InputError("give exactly one of participant_id and participant_code")
        with self.lock, self.sessions.begin() as s:
            if body.participant_id is not None:
                participant = s.get(Participant, body.participant_id)
                if participant is None:
                    raise NotFound(f"no participant with id {body.participant_id}")
            else:
                participant = s.scalar(
                    select(Participant).where(Participant.code == body.participant_code)
                )
                if participant is None:
                    raise NotFound(f"no participant with code {body.participant_code!r}")
            protocol = s.get(Protocol, body.protocol_id)
            if protocol is None:
                raise NotFound(f"no protocol with id {body.protocol_id}")
            simulated = self.simulated_default if body.simulated is None else body.simulated
            order = make_order(
                protocol.condition_names,
                protocol.repetitions,
                protocol.order_policy,
                protocol.seed,
                participant_code=participant.code,
                completed_participants=completed_participants(s, protocol.id, simulated=simulated),
            )
            session = StudySession(
                participant=participant,
                protocol=protocol,
                condition_order=list(order.conditions_by_slot),
                order_seed=order.rng_seed,
                order_inputs=order.provenance(),
                status=SessionStatus.PLANNED,
                simulated=simulated,
                station=self.station,
                notes=body.notes,
                software_version_id=self.software_version_id,
            )
            s.add(session)
            protocol.locked = True
            for slot, name in enumerate(order.conditions_by_slot):
                s.add(
                    Trial(
                        session=session,
                        slot=slot,
                        attempt=1,
                        condition_name=name,
                        condition=protocol.condition(name),
                        status=TrialStatus.PENDING,
                        target_depth_m=protocol.target_depth_m,
                        simulated=simulated,
                        software_version_id=self.software_version_id,
                    )
                )
            s.flush()
            operator_event(s, "create session", session_id=session.id, details=order.provenance())
            session_id = session.id
        return self.feed.session_changed(session_id)

    def start(self, session_id: int) -> SessionDetail:
        with self.lock, self.sessions.begin() as s:
            session = find_session(s, session_id)
            if session.status is not SessionStatus.PLANNED:
                raise Conflict(
                    f"session {session_id} is {session.status.value}: only a planned one starts"
                )
            if session.participant.consented_at is None:
                raise Conflict(
                    f"participant {session.participant.code} has no consent recorded: "
                    "record the date of consent on the Participants page first"
                )
            other = active_session(s, self.station)
            if other is not None:
                raise Conflict(
                    f"session {other.id} is {other.status.value} on this station: "
                    "complete or abort it first"
                )
            session.status = SessionStatus.RUNNING
            session.started_at = datetime.now(UTC)
            operator_event(s, "start session", session_id=session_id)
            n_slots = len(session.condition_order)
            target = session.protocol.target_depth_m
        self._active_session_id = session_id
        self.prompts.update(
            cause="session",
            session_status="running",
            phase=int(TrialPhase.NONE),  # a new session: nothing of the last one's trials
            depth_m=0.0,
            trial_number=1,
            n_trials=n_slots,
            target_depth_m=target,
        )
        return self.feed.session_changed(session_id)

    def pause(self, session_id: int) -> SessionDetail:
        return self._transition(
            session_id, (SessionStatus.RUNNING,), SessionStatus.PAUSED, "pause session"
        )

    def resume(self, session_id: int) -> SessionDetail:
        return self._transition(
            session_id, (SessionStatus.PAUSED,), SessionStatus.RUNNING, "resume session"
        )

    def complete(self, session_id: int) -> SessionDetail:
        return self._transition(
            session_id, ACTIVE_SESSION, SessionStatus.COMPLETED, "complete session"
        )

    def abort(self, session_id: int, reason: str) -> SessionDetail:
        return self._transition(
            session_id,
            (SessionStatus.PLANNED, *ACTIVE_SESSION),
            SessionStatus.ABORTED,
            "abort session",
            reason,
        )

    def _transition(
        self,
        session_id: int,
        allowed: tuple[SessionStatus, ...],
        to: SessionStatus,
        what: str,
        reason: str | None = None,
    ) -> SessionDetail:
        with self.lock, self.sessions.begin() as s:
            session = find_session(s, session_id)
            if session.status not in allowed:
                names = " or ".join(a.value for a in allowed)
                raise Conflict(
                    f"session {session_id} is {session.status.value}: "
                    f"cannot {what.split()[0]} it (it must be {names})"
                )
            active = [t for t in session.trials if t.status in UNFINISHED_TRIAL]
            if active:
                raise Conflict(
                    f"trial {active[0].id} is {active[0].status.value}: "
                    f"end or abort it before you {what.split()[0]} the session"
                )
            session.status = to
            if to in (SessionStatus.COMPLETED, SessionStatus.ABORTED):
                session.ended_at = datetime.now(UTC)
            operator_event(s, what, session_id=session_id, details={"reason": reason})
        if to in ACTIVE_SESSION:
            self._active_session_id = session_id
        elif self._active_session_id == session_id:
            self._active_session_id = None
        self.prompts.update(cause="session", session_status=to.value)
        return self.feed.session_changed(session_id)

    def trial_finished(self, trial_id: int) -> int | None:
        """A trial of a session finished: complete the session once every slot has a
        completed, valid attempt. The trial's session id (None for an unknown trial)."""
        with self.lock, self.sessions.begin() as s:
            trial = s.get(Trial, trial_id)
            if trial is None:
                return None
            session = find_session(s, trial.session_id)
            where = progress(session)
            if session.status is SessionStatus.RUNNING and where["n_completed"] == where["n_slots"]:
                session.status = SessionStatus.COMPLETED
                session.ended_at = datetime.now(UTC)
                s.add(
                    Event(
                        session_id=session.id,
                        kind=EventKind.INFO,
                        text="session completed: every slot has a valid trial",
                    )
                )
                if self._active_session_id == session.id:
                    self._active_session_id = None
                self.prompts.update(cause="session", session_status="completed")
            return session.id
