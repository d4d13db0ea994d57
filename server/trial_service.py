"""The trial state machine of one station.

    pending -> armed -> running -> completed | aborted | faulted

Arming is the operator's (one trial at a time per station, the newest attempt of its slot,
in a running session); running and the end are the controller's phases, via the recorder. A
redo is a new pending attempt of the same slot; the old one is kept. Every change is one
transaction with an `operator` event in it.

Errors: NotFound (404), Conflict (409: the action does not fit the trial's state),
InputError (422), ControllerUnavailable (503), ControllerRefused (409).
"""

from __future__ import annotations

import threading
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from controller.conditions import parse_condition
from controller.errors import InputError
from controller.safety import SafetyLimits
from server.arming import arm_order
from server.console_feed import ConsoleFeed
from server.errors import Conflict
from server.journal import operator_event
from server.models import (
    ACTIVE_SESSION,
    UNFINISHED_TRIAL,
    Event,
    SessionStatus,
    StudySession,
    Trial,
    TrialStatus,
)
from server.prompts import PromptHub
from server.recorder import Recorder
from server.recorder.phases import runs_trial
from server.schemas import TrialArm, TrialPublic, TrialRedo, TrialUpdate
from server.session_service import SessionService
from server.supervisor import ControllerLink, ControllerRefused, ControllerUnavailable
from server.views import active_trial, counts, find_trial, is_latest

WAIT_FINISH_S = 3.0
"""How long abort/end wait for the recorder to finish the trial before answering, s."""


class TrialService:
    """Trials of one station. Methods block: call them from a threadpool.

    lock: the station's one lock over session and trial changes (the session service's).
    data_dir: where registered models are written for the controller to load.
    limits: the station's safety settings (their physical bounds on what is armed).
    simulated: the station's robot is the simulation (only then the oracle source exists).
    """

    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        station: str,
        lock: threading.RLock,
        link: ControllerLink,
        recorder: Recorder,
        prompts: PromptHub,
        feed: ConsoleFeed,
        session_service: SessionService,
        data_dir: Path,
        limits: SafetyLimits | None = None,
        wait_finish_s: float = WAIT_FINISH_S,
        simulated: bool = True,
    ) -> None:
        self.sessions = sessions
        self.station = station
        self.lock = lock
        self.link = link
        self.recorder = recorder
        self.prompts = prompts
        self.feed = feed
        self.session_service = session_service
        self.data_dir = Path(data_dir)
        self.limits = limits or SafetyLimits()
        """The station's physical bounds: a stored condition outside them is not armed."""
        self.wait_finish_s = wait_finish_s
        self.simulated = simulated  # the robot is the simulation: oracle is allowed
        self.software_version_id: int | None = None
        self._finished: dict[int, threading.Event] = {}

    def get(self, trial_id: int) -> TrialPublic:
        return self.feed.trial(trial_id)

    # ------------------------------------------------------------------ arm

    def arm(self, trial_id: int, body: TrialArm) -> TrialPublic:
        """Send the trial's condition to the controller; its START prompt follows."""
        with self.lock:
            with self.sessions.begin() as s:
                trial = find_trial(s, trial_id)
                session = trial.session
                self._check_armable(s, trial, session)
                order = arm_order(s, trial, body, self.data_dir, simulated=self.simulated)
                self.limits.check_condition(
                    parse_condition(order.condition), order.target_depth_m, where="condition"
                )
                self.link.check_available()
                trial.status = TrialStatus.ARMED
                trial.started_at = datetime.now(UTC)
                trial.controller_trial_id = trial.id
                trial.surface_x_m = body.surface_x_m
                trial.model_sha256 = order.model.sha256 if order.model else None
                trial.model_id = order.model.model_id if order.model else None
                trial.subtask_source = order.source_text
                trial.run_index = 1 + max(
                    (t.run_index or 0 for t in session.trials if t.id != trial.id), default=0
                )
                trial.software_version_id = self.software_version_id or trial.software_version_id
                operator_event(
                    s, "arm", session_id=session.id, trial_id=trial.id, details=order.details()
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
                self.link.request("arm", **order.fields())
            except (ControllerUnavailable, ControllerRefused) as exc:
                self.recorder.discard_trial(trial_id)
                self._disarm(trial_id, session_id, f"arm failed: {exc}")
                if isinstance(exc, ControllerRefused):
                    raise ControllerRefused(f"the controller refused to arm: {exc}") from None
                raise
        return self.feed.trial_changed(trial_id)

    def _disarm(self, trial_id: int, session_id: int, why: str) -> None:
        """The controller did not take the trial: pending again, if nothing was recorded."""
        with self.sessions.begin() as s:
            trial = find_trial(s, trial_id)
            if trial.status is TrialStatus.ARMED and trial.n_samples == 0:
                trial.status = TrialStatus.PENDING
                trial.started_at = None
                trial.controller_trial_id = None
                trial.surface_x_m = None
                trial.model_sha256 = None
                trial.model_id = None
                trial.subtask_source = None
                trial.run_index = None
            operator_event(s, why, session_id=session_id, trial_id=trial_id)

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
        active = active_trial(s, self.station)
        if active is not None:
            raise Conflict(
                f"trial {active.id} (slot {active.slot}) is {active.status.value}: "
                "end or abort it first"
            )

    # ------------------------------------------------------------------ abort, end

    def abort(self, trial_id: int, reason: str) -> TrialPublic:
        """Abort an armed or running trial (the attempt is kept, status aborted)."""
        return self._stop_trial(trial_id, "abort", reason)

    def end(self, trial_id: int) -> TrialPublic:
        """End a running trial now, as completed."""
        return self._stop_trial(trial_id, "end", "ended by the operator")

    def _stop_trial(self, trial_id: int, command: str, reason: str) -> TrialPublic:
        waiter = threading.Event()
        with self.lock:
            with self.sessions.begin() as s:
                trial = find_trial(s, trial_id)
                if trial.status not in UNFINISHED_TRIAL:
                    raise Conflict(
                        f"trial {trial_id} is {trial.status.value}: only an armed or running "
                        f"trial can be {'aborted' if command == 'abort' else 'ended'}"
                    )
                operator_event(
                    s,
                    command,
                    session_id=trial.session_id,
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
        return self.feed.trial_changed(trial_id)

    def _controller_runs(self, trial_id: int) -> bool:
        """Whether the controller says it runs this trial now."""
        try:
            status = self.link.request("status")
        except (ControllerUnavailable, ControllerRefused):
            return False
        return runs_trial(status, trial_id)

    # ------------------------------------------------------------------ redo, invalidate, edit

    def redo(self, trial_id: int, body: TrialRedo) -> TrialPublic:
        """A new pending attempt of the trial's slot; the old attempt stays as it is."""
        with self.lock, self.sessions.begin() as s:
            trial = find_trial(s, trial_id)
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
            queued = self._queued_after(s, trial)
            if queued is None and not is_latest(s, trial):
                raise Conflict(
                    f"trial {trial_id} is not the newest attempt of slot {trial.slot}: "
                    "redo the newest one"
                )
            if body.mark_invalid and not trial.invalid:
                trial.invalid = True
                trial.invalid_reason = "redone" + (f": {body.reason}" if body.reason else "")
            # A slot left without a valid attempt was re-queued already: that attempt is the redo.
            new = queued or self._new_attempt(s, trial)
            operator_event(
                s,
                "redo",
                session_id=session.id,
                trial_id=trial_id,
                details={"new_trial_id": new.id, "reason": body.reason},
            )
            new_id, session_id = new.id, session.id
        self.feed.trial_changed(trial_id)
        self.feed.session_changed(session_id)
        return self.feed.trial_changed(new_id)

    def _new_attempt(self, s: Session, trial: Trial) -> Trial:
        """A new pending attempt of the trial's slot (flushed: it has its id)."""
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
        return new

    @staticmethod
    def _queued_after(s: Session, trial: Trial) -> Trial | None:
        """The pending attempt re-queued right after this one (its slot's newest), if this
        one was not redone yet."""
        newest = s.scalar(
            select(Trial)
            .where(Trial.session_id == trial.session_id, Trial.slot == trial.slot)
            .order_by(Trial.attempt.desc())
            .limit(1)
        )
        if newest is None or newest.status is not TrialStatus.PENDING:
            return None
        if newest.attempt != trial.attempt + 1:
            return None
        redone = s.scalar(
            select(func.count()).where(Event.trial_id == trial.id, Event.text == "redo")
        )
        return None if redone else newest

    def _requeue(self, s: Session, trial: Trial, why: str) -> int | None:
        """Queue a new attempt of a slot its newest, finished attempt leaves without a valid
        trial (the protocol's `requeue` rule places it: server.views.queue_order). The new
        trial's id; None when the slot counts or the session is over."""
        if trial.session.status not in ACTIVE_SESSION or not trial.status.finished:
            return None
        if counts(trial) or not is_latest(s, trial):
            return None
        new = self._new_attempt(s, trial)
        operator_event(
            s,
            "requeue",
            session_id=trial.session_id,
            trial_id=trial.id,
            details={"new_trial_id": new.id, "reason": why, "rule": trial.session.protocol.requeue},
        )
        return new.id

    def requeue_finished(self, trial_id: int) -> int | None:
        """After a trial finished: re-queue its slot if it did not fill it."""
        with self.lock, self.sessions.begin() as s:
            trial = find_trial(s, trial_id)
            why = trial.incomplete_reason or trial.invalid_reason or trial.status.value
            return self._requeue(s, trial, why)

    def invalidate(self, trial_id: int, reason: str) -> TrialPublic:
        with self.lock, self.sessions.begin() as s:
            trial = find_trial(s, trial_id)
            trial.invalid = True
            trial.invalid_reason = reason
            operator_event(
                s,
                "invalidate",
                session_id=trial.session_id,
                trial_id=trial_id,
                details={"reason": reason},
            )
            new_id = self._requeue(s, trial, f"marked invalid: {reason}")
            session_id = trial.session_id
        if new_id is not None:
            self.feed.trial_changed(new_id)
        self.feed.session_changed(session_id)
        return self.feed.trial_changed(trial_id)

    def update(self, trial_id: int, body: TrialUpdate) -> TrialPublic:
        """Notes, and invalid with its reason (or valid again)."""
        given = body.model_dump(exclude_unset=True)
        if given.get("invalid") and not given.get("invalid_reason"):
            raise InputError("invalid_reason: required when invalid is true")
        if "invalid_reason" in given and "invalid" not in given:
            raise InputError("invalid_reason: give it together with invalid: true")
        with self.lock, self.sessions.begin() as s:
            trial = find_trial(s, trial_id)
            if "notes" in given:
                trial.notes = given["notes"]
            if "invalid" in given and given["invalid"] is not None:
                trial.invalid = bool(given["invalid"])
                trial.invalid_reason = given.get("invalid_reason") if trial.invalid else None
                operator_event(
                    s,
                    "invalidate" if trial.invalid else "validate",
                    session_id=trial.session_id,
                    trial_id=trial_id,
                    details={"reason": trial.invalid_reason},
                )
            new_id = None
            if trial.invalid:
                new_id = self._requeue(s, trial, f"marked invalid: {trial.invalid_reason}")
            session_id = trial.session_id
        if new_id is not None:
            self.feed.trial_changed(new_id)
        self.feed.session_changed(session_id)
        return self.feed.trial_changed(trial_id)

    # ------------------------------------------------------------------ the recorder's news

    def on_trial_update(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        """The recorder changed a trial's status (running, or finished): a finished one may
        complete its session, and wakes an abort or end waiting for it."""
        if status.finished:
            new_id = self.requeue_finished(trial_id)
            if new_id is not None:
                self.feed.trial_changed(new_id)
            session_id = self.session_service.trial_finished(trial_id)
            waiter = self._finished.get(trial_id)
            if waiter is not None:
                waiter.set()
            if session_id is not None:
                self.feed.session_changed(session_id)
        self.feed.trial_changed(trial_id)
