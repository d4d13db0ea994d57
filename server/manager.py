"""The experiment manager: sessions, the trial state machine, and what the prompt page shows.

    session:  planned -> running <-> paused -> completed | aborted
    trial:    pending -> armed -> running -> completed | aborted | faulted
              (arm: the operator; running and the end: the controller's phases, via the
              recorder; a redo is a new attempt of the same slot, the old one is kept)

Every change is one database transaction, with an `operator` event in it, so a failed
request leaves nothing half-written. State lives in the database only: after a restart the
manager finds the station's running or paused session and carries on where it was.

Errors: NotFound (404), Conflict (409: the action does not fit the current state), InputError
(422: bad input), ControllerUnavailable (503), ControllerRefused (409).
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, selectinload, sessionmaker

from controller.conditions import parse_condition
from controller.errors import InputError, PhrilabError
from server.models import (
    Event,
    EventKind,
    Participant,
    Protocol,
    SessionStatus,
    StudySession,
    Trial,
    TrialStatus,
    active_model,
    completed_participants,
)
from server.orders import make_order
from server.prompts import PromptHub
from server.recorder import Recorder
from server.schemas import (
    SessionCreate,
    SessionDetail,
    SessionPublic,
    TrialArm,
    TrialPublic,
    TrialRedo,
    TrialUpdate,
)
from server.supervisor import ControllerLink, ControllerRefused, ControllerUnavailable

log = logging.getLogger("phrilab.server.manager")

ACTIVE_SESSION = (SessionStatus.RUNNING, SessionStatus.PAUSED)
ACTIVE_TRIAL = (TrialStatus.ARMED, TrialStatus.RUNNING)
RUNNING_PHASES = ("homing", "armed", "driving", "contact", "target", "retracted")
WAIT_FINISH_S = 3.0
"""How long abort/end wait for the recorder to finish the trial before answering, s."""


class NotFound(PhrilabError):
    """An id that does not exist (404)."""


class Conflict(PhrilabError):
    """The action does not fit the current state (409)."""


def _now() -> datetime:
    return datetime.now(UTC)


# ---------------------------------------------------------------------------- views


def trial_public(trial: Trial, latest: bool) -> TrialPublic:
    return TrialPublic.model_validate({**_columns(trial), "latest": latest})


def _columns(row: Any) -> dict[str, Any]:
    return {c.key: getattr(row, c.key) for c in row.__table__.columns}


def latest_attempts(trials: list[Trial]) -> dict[int, Trial]:
    latest: dict[int, Trial] = {}
    for trial in trials:
        held = latest.get(trial.slot)
        if held is None or trial.attempt > held.attempt:
            latest[trial.slot] = trial
    return latest


def _progress(session: StudySession) -> dict[str, Any]:
    """current_slot, n_completed, next_trial_id, active_trial_id of a loaded session."""
    n_slots = len(session.condition_order)
    latest = latest_attempts(list(session.trials))
    done = [
        slot in latest and latest[slot].status is TrialStatus.COMPLETED and not latest[slot].invalid
        for slot in range(n_slots)
    ]
    current = next((slot for slot in range(n_slots) if not done[slot]), n_slots)
    pending = [
        latest[slot].id
        for slot in range(n_slots)
        if slot in latest and latest[slot].status is TrialStatus.PENDING
    ]
    active = [t.id for t in session.trials if t.status in ACTIVE_TRIAL]
    return {
        "current_slot": current,
        "n_slots": n_slots,
        "n_completed": sum(done),
        "next_trial_id": pending[0] if pending else None,
        "active_trial_id": active[0] if active else None,
    }


def session_public(session: StudySession) -> SessionPublic:
    progress = _progress(session)
    return SessionPublic.model_validate(
        {
            **_columns(session),
            **progress,
            "participant_code": session.participant.code,
            "protocol_name": session.protocol.name,
        }
    )


def session_detail(session: StudySession) -> SessionDetail:
    latest = {t.id for t in latest_attempts(list(session.trials)).values()}
    return SessionDetail.model_validate(
        {
            **session_public(session).model_dump(),
            "trials": [trial_public(t, t.id in latest) for t in session.trials],
        }
    )


def is_latest(s: Session, trial: Trial) -> bool:
    newest = s.scalar(
        select(func.max(Trial.attempt)).where(
            Trial.session_id == trial.session_id, Trial.slot == trial.slot
        )
    )
    return trial.attempt == newest


def session_query() -> Any:
    return select(StudySession).options(
        selectinload(StudySession.trials),
        selectinload(StudySession.participant),
        selectinload(StudySession.protocol),
    )


# ---------------------------------------------------------------------------- manager


class ExperimentManager:
    """Sessions and trials of one station. Methods are blocking: call them from a threadpool."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        link: ControllerLink,
        recorder: Recorder,
        prompts: PromptHub,
        station: str,
        notify: Callable[[dict[str, Any]], None] = lambda message: None,
        software_version_id: int | None = None,
        simulated_default: bool = False,
        wait_finish_s: float = WAIT_FINISH_S,
        data_dir: Path = Path("data"),
    ) -> None:
        self.sessions = sessions
        self.data_dir = Path(data_dir)
        self.link = link
        self.recorder = recorder
        self.prompts = prompts
        self.station = station
        self.notify = notify
        self.software_version_id = software_version_id
        self.simulated_default = simulated_default
        self.wait_finish_s = wait_finish_s
        self._lock = threading.RLock()
        self._finished: dict[int, threading.Event] = {}
        self._active_session_id: int | None = None
        self.summary: dict[str, Any] = {"session": None, "trial": None}
        """The active session and trial, JSON-ready (the operator console's state stream)."""

    # ------------------------------------------------------------------ start-up

    def restore(self) -> None:
        """Pick up the station's running or paused session (after a restart)."""
        with self.sessions() as s:
            session = self._active_session(s)
            self._active_session_id = session.id if session else None
            if session is not None:
                progress = _progress(session)
                slot = min(progress["current_slot"], progress["n_slots"] - 1)
                self.prompts.update(
                    cause="restore",
                    session_status=session.status.value,
                    trial_number=slot + 1,
                    n_trials=progress["n_slots"],
                    target_depth_m=session.protocol.target_depth_m,
                )
                log.info(
                    "session %d (%s) is %s at slot %d of %d",
                    session.id,
                    session.participant.code,
                    session.status.value,
                    progress["current_slot"],
                    progress["n_slots"],
                )
        self._refresh_summary()

    def active_session_id(self) -> int | None:
        return self._active_session_id

    # ------------------------------------------------------------------ sessions

    def create_session(self, body: SessionCreate) -> SessionDetail:
        if (body.participant_id is None) == (body.participant_code is None):
            raise InputError("give exactly one of participant_id and participant_code")
        with self._lock, self.sessions.begin() as s:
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
            self._event(s, "create session", session_id=session.id, details=order.provenance())
            session_id = session.id
        return self._session_changed(session_id)

    def get_session(self, session_id: int) -> SessionDetail:
        with self.sessions() as s:
            return session_detail(self._session(s, session_id))

    def start_session(self, session_id: int) -> SessionDetail:
        with self._lock, self.sessions.begin() as s:
            session = self._session(s, session_id)
            if session.status is not SessionStatus.PLANNED:
                raise Conflict(
                    f"session {session_id} is {session.status.value}: only a planned one starts"
                )
            if session.participant.consented_at is None:
                raise Conflict(
                    f"participant {session.participant.code} has no consent recorded "
                    "(set consented_at first)"
                )
            other = self._active_session(s)
            if other is not None:
                raise Conflict(
                    f"session {other.id} is {other.status.value} on this station: "
                    "complete or abort it first"
                )
            session.status = SessionStatus.RUNNING
            session.started_at = _now()
            self._event(s, "start session", session_id=session_id)
            n_slots = len(session.condition_order)
            target = session.protocol.target_depth_m
        self._active_session_id = session_id
        self.prompts.update(
            cause="session",
            session_status="running",
            trial_number=1,
            n_trials=n_slots,
            target_depth_m=target,
        )
        return self._session_changed(session_id)

    def pause_session(self, session_id: int) -> SessionDetail:
        return self._session_transition(
            session_id, (SessionStatus.RUNNING,), SessionStatus.PAUSED, "pause session"
        )

    def resume_session(self, session_id: int) -> SessionDetail:
        return self._session_transition(
            session_id, (SessionStatus.PAUSED,), SessionStatus.RUNNING, "resume session"
        )

    def complete_session(self, session_id: int) -> SessionDetail:
        return self._session_transition(
            session_id, ACTIVE_SESSION, SessionStatus.COMPLETED, "complete session"
        )

    def abort_session(self, session_id: int, reason: str) -> SessionDetail:
        return self._session_transition(
            session_id,
            (SessionStatus.PLANNED, *ACTIVE_SESSION),
            SessionStatus.ABORTED,
            "abort session",
            reason,
        )

    def _session_transition(
        self,
        session_id: int,
        allowed: tuple[SessionStatus, ...],
        to: SessionStatus,
        what: str,
        reason: str | None = None,
    ) -> SessionDetail:
        with self._lock, self.sessions.begin() as s:
            session = self._session(s, session_id)
            if session.status not in allowed:
                names = " or ".join(a.value for a in allowed)
                raise Conflict(
                    f"session {session_id} is {session.status.value}: "
                    f"cannot {what.split()[0]} it (it must be {names})"
                )
            active = [t for t in session.trials if t.status in ACTIVE_TRIAL]
            if active:
                raise Conflict(
                    f"trial {active[0].id} is {active[0].status.value}: "
                    f"end or abort it before you {what.split()[0]} the session"
                )
            session.status = to
            if to in (SessionStatus.COMPLETED, SessionStatus.ABORTED):
                session.ended_at = _now()
            self._event(s, what, session_id=session_id, details={"reason": reason})
        if to in ACTIVE_SESSION:
            self._active_session_id = session_id
        elif self._active_session_id == session_id:
            self._active_session_id = None
        self.prompts.update(cause="session", session_status=to.value)
        return self._session_changed(session_id)

    # ------------------------------------------------------------------ trials

    def get_trial(self, trial_id: int) -> TrialPublic:
        with self.sessions() as s:
            trial = self._trial(s, trial_id)
            return trial_public(trial, is_latest(s, trial))

    def arm(self, trial_id: int, body: TrialArm) -> TrialPublic:
        """Send the trial's condition to the controller; its START prompt follows."""
        with self._lock:
            with self.sessions.begin() as s:
                trial = self._trial(s, trial_id)
                session = trial.session
                self._check_armable(s, trial, session)
                fields = self._arm_fields(s, trial, body)
                self.link.check_available()
                trial.status = TrialStatus.ARMED
                trial.started_at = _now()
                trial.controller_trial_id = trial.id
                trial.surface_x_m = body.surface_x_m
                trial.model_sha256 = fields.pop("_sha256", None)
                trial.model_id = fields.pop("_model_id", None)
                trial.software_version_id = self.software_version_id or trial.software_version_id
                self._event(
                    s,
                    "arm",
                    session_id=session.id,
                    trial_id=trial.id,
                    details={k: v for k, v in fields.items() if k != "condition"},
                )
                session_id, slot = session.id, trial.slot
                n_slots, target = len(session.condition_order), trial.target_depth_m
            self.recorder.open_trial(trial_id, session_id)
            self.prompts.update(
                cause="arm",
                trial_number=slot + 1,
                n_trials=n_slots,
                target_depth_m=target,
                session_status="running",
            )
            try:
                self.link.request("arm", **fields)
            except (ControllerUnavailable, ControllerRefused) as exc:
                self.recorder.discard_trial(trial_id)
                with self.sessions.begin() as s:
                    trial = self._trial(s, trial_id)
                    if trial.status is TrialStatus.ARMED and trial.n_samples == 0:
                        trial.status = TrialStatus.PENDING
                        trial.started_at = None
                        trial.controller_trial_id = None
                        trial.surface_x_m = None
                        trial.model_sha256 = None
                        trial.model_id = None
                    self._event(s, f"arm failed: {exc}", session_id=session_id, trial_id=trial_id)
                if isinstance(exc, ControllerRefused):
                    raise ControllerRefused(f"the controller refused to arm: {exc}") from None
                raise
        return self._trial_changed(trial_id)

    def _check_armable(self, s: Session, trial: Trial, session: StudySession) -> None:
        if session.status is not SessionStatus.RUNNING:
            hint = {
                SessionStatus.PLANNED: "start it first",
                SessionStatus.PAUSED: "resume it first",
            }.get(session.status, "it is over")
            raise Conflict(f"session {session.id} is {session.status.value}: {hint}")
        if session.station not in (None, self.station):
            raise Conflict(f"session {session.id} runs on station {session.station!r}")
        if not is_latest(s, trial):
            raise Conflict(
                f"trial {trial.id} is attempt {trial.attempt} of slot {trial.slot}, "
                "and a newer attempt exists: arm that one"
            )
        if trial.status is not TrialStatus.PENDING:
            raise Conflict(
                f"trial {trial.id} is {trial.status.value}: only a pending trial can be armed "
                "(redo it for a new attempt)"
            )
        active = self._active_trial(s)
        if active is not None:
            raise Conflict(
                f"trial {active.id} (slot {active.slot}) is {active.status.value}: "
                "end or abort it first"
            )

    def _arm_fields(self, s: Session, trial: Trial, body: TrialArm) -> dict[str, Any]:
        """The arm command's fields (plus `_sha256`, `_model_id` for the trial row). The source:
        as given; else the registry's active model; else the sim's ground truth (oracle)."""
        condition = parse_condition(trial.condition, where=f"trial {trial.id} condition")
        if condition.schedule == "distance" and body.surface_x_m is None:
            raise InputError(
                f"surface_x_m: condition {condition.name!r} has a distance schedule, "
                "so arming needs the calibrated surface position"
            )
        registered = None
        if body.source in (None, "model") and not body.model:
            registered = active_model(s)
        source = body.source or ("model" if body.model or registered else "oracle")
        fields: dict[str, Any] = {
            "trial_id": trial.id,
            "condition": condition.to_dict(),
            "target_depth_m": trial.target_depth_m,
            "surface_x_m": "detect" if body.surface_x_m is None else body.surface_x_m,
            "source": source,
        }
        if source == "model" and registered is not None:
            from server.registry import model_path  # numpy only: validates nothing here

            fields["model"] = str(model_path(self.data_dir, registered).resolve())
            fields["_sha256"] = registered.sha256
            fields["_model_id"] = registered.id
        elif source == "model":
            if not body.model:
                raise InputError(
                    "model: source 'model' needs a model file (or an active registered model)"
                )
            path = Path(body.model)
            if not path.is_file():
                raise InputError(f"model: no model file {body.model!r}")
            fields["model"] = str(path.resolve())
            fields["_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
        elif body.model:
            raise InputError(f"model: a model file needs source 'model', not {source!r}")
        return fields

    def abort(self, trial_id: int, reason: str) -> TrialPublic:
        """Abort an armed or running trial (the attempt is kept, status aborted)."""
        return self._stop_trial(trial_id, "abort", reason)

    def end(self, trial_id: int) -> TrialPublic:
        """End a running trial now, as completed."""
        return self._stop_trial(trial_id, "end", "ended by the operator")

    def _stop_trial(self, trial_id: int, command: str, reason: str) -> TrialPublic:
        waiter = threading.Event()
        with self._lock:
            with self.sessions.begin() as s:
                trial = self._trial(s, trial_id)
                if trial.status not in ACTIVE_TRIAL:
                    raise Conflict(
                        f"trial {trial_id} is {trial.status.value}: only an armed or running "
                        f"trial can be {'aborted' if command == 'abort' else 'ended'}"
                    )
                session_id = trial.session_id
                self._event(
                    s,
                    command,
                    session_id=session_id,
                    trial_id=trial_id,
                    details={"reason": reason},
                )
            self._finished[trial_id] = waiter
            runs = self._controller_runs(trial_id)
            if runs:
                try:
                    if command == "abort":
                        self.link.request("abort", reason=reason)
                    else:
                        self.link.request("end")
                except ControllerRefused:
                    runs = self._controller_runs(trial_id)  # it finished meanwhile?
                except ControllerUnavailable:
                    runs = False
            if not runs:
                if command == "end":
                    self._finished.pop(trial_id, None)
                    raise Conflict(
                        f"the controller is not running trial {trial_id}, so it cannot end as "
                        "completed: abort it instead"
                    )
                self.recorder.abandon(trial_id, TrialStatus.ABORTED, f"aborted: {reason}")
        waiter.wait(self.wait_finish_s)
        self._finished.pop(trial_id, None)
        return self._trial_changed(trial_id)

    def _controller_runs(self, trial_id: int) -> bool:
        try:
            status = self.link.request("status")
        except (ControllerUnavailable, ControllerRefused):
            return False
        return status.get("trial_id") == trial_id and status.get("phase") in RUNNING_PHASES

    def redo(self, trial_id: int, body: TrialRedo) -> TrialPublic:
        """A new pending attempt of the trial's slot; the old attempt stays as it is."""
        with self._lock, self.sessions.begin() as s:
            trial = self._trial(s, trial_id)
            session = trial.session
            if session.status not in ACTIVE_SESSION:
                raise Conflict(f"session {session.id} is {session.status.value}: nothing to redo")
            if not trial.status.finished:
                raise Conflict(
                    f"trial {trial_id} is {trial.status.value}: "
                    + (
                        "it has not run yet"
                        if trial.status is TrialStatus.PENDING
                        else "abort it first, then redo it"
                    )
                )
            if not is_latest(s, trial):
                raise Conflict(
                    f"trial {trial_id} is not the newest attempt of slot {trial.slot}: "
                    "redo the newest one"
                )
            if body.mark_invalid and not trial.invalid:
                trial.invalid = True
                trial.invalid_reason = "redone" + (f": {body.reason}" if body.reason else "")
            new = Trial(
                session_id=trial.session_id,
                slot=trial.slot,
                attempt=trial.attempt + 1,
                condition_name=trial.condition_name,
                condition=trial.condition,
                status=TrialStatus.PENDING,
                target_depth_m=trial.target_depth_m,
                simulated=trial.simulated,
                software_version_id=self.software_version_id,
            )
            s.add(new)
            s.flush()
            self._event(
                s,
                "redo",
                session_id=session.id,
                trial_id=trial_id,
                details={"new_trial_id": new.id, "reason": body.reason},
            )
            new_id, session_id = new.id, session.id
        self._trial_changed(trial_id)
        self._session_changed(session_id)
        return self._trial_changed(new_id)

    def invalidate(self, trial_id: int, reason: str) -> TrialPublic:
        with self._lock, self.sessions.begin() as s:
            trial = self._trial(s, trial_id)
            trial.invalid = True
            trial.invalid_reason = reason
            self._event(
                s,
                "invalidate",
                session_id=trial.session_id,
                trial_id=trial_id,
                details={"reason": reason},
            )
            session_id = trial.session_id
        self._session_changed(session_id)
        return self._trial_changed(trial_id)

    def update_trial(self, trial_id: int, body: TrialUpdate) -> TrialPublic:
        given = body.model_dump(exclude_unset=True)
        if given.get("invalid") and not given.get("invalid_reason"):
            raise InputError("invalid_reason: required when invalid is true")
        if "invalid_reason" in given and "invalid" not in given:
            raise InputError("invalid_reason: give it together with invalid: true")
        with self._lock, self.sessions.begin() as s:
            trial = self._trial(s, trial_id)
            if "notes" in given:
                trial.notes = given["notes"]
            if "invalid" in given and given["invalid"] is not None:
                trial.invalid = bool(given["invalid"])
                trial.invalid_reason = given.get("invalid_reason") if trial.invalid else None
                self._event(
                    s,
                    "invalidate" if trial.invalid else "validate",
                    session_id=trial.session_id,
                    trial_id=trial_id,
                    details={"reason": trial.invalid_reason},
                )
            session_id = trial.session_id
        self._session_changed(session_id)
        return self._trial_changed(trial_id)

    # ------------------------------------------------------------------ controller

    def controller_command(self, command: str, **fields: Any) -> dict[str, Any]:
        """estop, reset, tare or home, logged as an operator event of the active session."""
        try:
            result = self.link.request(command, **fields)
            outcome = "ok"
        except (ControllerUnavailable, ControllerRefused) as exc:
            outcome = str(exc)
            raise
        finally:
            with self.sessions.begin() as s:
                self._event(
                    s,
                    command,
                    session_id=self._active_session_id,
                    details={**fields, "outcome": outcome},
                )
        return result

    def note_controller_exit(self, reason: str) -> None:
        with self.sessions.begin() as s:
            s.add(
                Event(
                    session_id=self._active_session_id,
                    kind=EventKind.FAULT,
                    text=reason[:500],
                )
            )
        self.notify({"type": "controller", "state": "exited", "reason": reason})

    # ------------------------------------------------------------------ recorder callback

    def on_trial_update(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        """The recorder changed a trial's status (running, or finished)."""
        if status.finished:
            with self._lock, self.sessions.begin() as s:
                trial = s.get(Trial, trial_id)
                if trial is not None:
                    session = self._session(s, trial.session_id)
                    progress = _progress(session)
                    if (
                        session.status is SessionStatus.RUNNING
                        and progress["n_completed"] == progress["n_slots"]
                    ):
                        session.status = SessionStatus.COMPLETED
                        session.ended_at = _now()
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
                    session_id = session.id
                else:
                    session_id = None
            waiter = self._finished.get(trial_id)
            if waiter is not None:
                waiter.set()
            if session_id is not None:
                self._session_changed(session_id)
        self._trial_changed(trial_id)

    # ------------------------------------------------------------------ helpers

    def _trial(self, s: Session, trial_id: int) -> Trial:
        trial = s.get(Trial, trial_id)
        if trial is None:
            raise NotFound(f"no trial with id {trial_id}")
        return trial

    def _session(self, s: Session, session_id: int) -> StudySession:
        session = s.scalar(session_query().where(StudySession.id == session_id))
        if session is None:
            raise NotFound(f"no session with id {session_id}")
        return session

    def _active_session(self, s: Session) -> StudySession | None:
        return s.scalar(
            session_query()
            .where(StudySession.status.in_(ACTIVE_SESSION), StudySession.station == self.station)
            .order_by(StudySession.started_at.desc(), StudySession.id.desc())
            .limit(1)
        )

    def _active_trial(self, s: Session) -> Trial | None:
        return s.scalar(
            select(Trial)
            .join(StudySession)
            .where(Trial.status.in_(ACTIVE_TRIAL), StudySession.station == self.station)
            .limit(1)
        )

    def _event(
        self,
        s: Session,
        text: str,
        *,
        session_id: int | None = None,
        trial_id: int | None = None,
        details: dict[str, Any] | None = None,
    ) -> None:
        s.add(
            Event(
                session_id=session_id,
                trial_id=trial_id,
                kind=EventKind.OPERATOR,
                text=text[:500],
                details=details,
            )
        )

    def _trial_changed(self, trial_id: int) -> TrialPublic:
        trial = self.get_trial(trial_id)
        self.notify({"type": "trial", "trial": trial.model_dump(mode="json")})
        self._refresh_summary()
        return trial

    def _session_changed(self, session_id: int) -> SessionDetail:
        detail = self.get_session(session_id)
        public = SessionPublic.model_validate(detail.model_dump(exclude={"trials"}))
        self.notify({"type": "session", "session": public.model_dump(mode="json")})
        self._refresh_summary()
        return detail

    def _refresh_summary(self) -> None:
        with self.sessions() as s:
            session = self._active_session(s)
            trial = self._active_trial(s)
            self.summary = {
                "session": session_public(session).model_dump(mode="json") if session else None,
                "trial": trial_public(trial, True).model_dump(mode="json") if trial else None,
            }
