"""Crash recovery: trials the database still shows armed or running when the server starts
(it was killed) get their missing tail from the trial log and are finished from it; one whose
log never finished stays open until the controller's status says whether it still runs it."""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from controller.wire import PHASE
from server.models import Event, EventKind, StudySession, Trial, TrialStatus
from server.recorder import trial_logs
from server.recorder.open_trials import OpenTrials
from server.recorder.store import UNFINISHED, TrialStore, event_key
from server.recorder.work import STATUS_OF_PHASE, event_row

log = logging.getLogger("phrilab.server.recorder")

OUTCOME_STATUS = {"done": TrialStatus.COMPLETED, "aborted": TrialStatus.ABORTED}
"""Trial-log trailer outcomes; anything else ("faulted", "interrupted") is faulted."""


def unfinished(station: str | None) -> Any:
    """The query of (trial id, session id) of unfinished trials; only this station's (None:
    every station's)."""
    query = select(Trial.id, Trial.session_id).where(Trial.status.in_(UNFINISHED))
    if station is not None:  # other stations sharing the database run their own
        query = query.join(StudySession).where(StudySession.station == station)
    return query.order_by(Trial.id)


class Recovery:
    """Recovers the unfinished trials into `store` (the writer thread, before anything else)."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        store: TrialStore,
        open_trials: OpenTrials,
        station: str | None,
    ) -> None:
        self.sessions = sessions
        self.store = store
        self.open_trials = open_trials
        self.station = station

    def rows(self) -> list[tuple[int, int | None]]:
        with self.sessions() as s:
            return [(int(t), sid) for t, sid in s.execute(unfinished(self.station)).all()]

    def run(self) -> None:
        for trial_id, session_id in self.rows():
            try:
                self.recover_trial(trial_id, session_id)
            except Exception as exc:  # one bad trial must not stop the others
                log.exception("recovering trial %d", trial_id)
                self.store.errors.note(f"recovering trial {trial_id}: {exc!r}")

    def recover_trial(self, trial_id: int, session_id: int | None) -> None:
        store = self.store
        state = store.state(trial_id, session_id)
        state.recovered = True
        with self.sessions() as s:
            for row in s.scalars(select(Event).where(Event.trial_id == trial_id)):
                state.event_keys.add(
                    event_key(trial_id, row.seq, row.kind.value, row.code, row.text)
                )
        before = state.last_seq
        # The log is read once: a controller may still be writing it, and what is stored and
        # the outcome decided must come from the same reading (a second reading could find
        # the trial finished while the first had none of its records).
        path, trial_file = trial_logs.read_log(store.log_dir, trial_id, store.errors.note)
        logged = (
            trial_logs.trial_records(trial_file, trial_id)
            if trial_file is not None
            else trial_logs.no_records()
        )
        stored = store.store(state, trial_logs.no_records(), fill_tail=True, logged=logged)
        outcome: TrialStatus | None = None
        reason = ""
        if trial_file is not None:
            for ev in trial_file.events:
                store.events.append(trial_logs.log_event_row(ev, trial_id, state.session_id))
            if len(logged) and int(logged["phase"][-1]) >= PHASE.DONE:
                outcome = STATUS_OF_PHASE[int(logged["phase"][-1])]
            elif trial_file.finished:
                got = trial_file.trailer.get("outcome", "interrupted")
                outcome = OUTCOME_STATUS.get(got, TrialStatus.FAULTED)
                reason = f"trial log outcome {got!r}"
        note = (
            f"recovered {stored} samples from the trial log {path.name} after a server restart "
            f"(stored up to seq {before})"
            if path is not None
            else "no trial log found after a server restart"
        )
        log.info("trial %d: %s", trial_id, note)
        store.events.append(
            event_row(
                EventKind.INFO,
                note,
                trial_id=trial_id,
                session_id=state.session_id,
                details={"recovered_samples": stored, "log": path.name if path else None},
            )
        )
        store.store_events()
        if outcome is not None:
            self.open_trials.close(trial_id)
            store.finalize(
                trial_id, outcome, reason or "finished while the server was down (trial log)"
            )
