"""The writer thread's database side: the samples of each open trial (holes filled from its
trial log, gaps that stay recorded), its status as its phases pass, its finish, and the
events table. Used by the writer thread only."""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, insert, select, update
from sqlalchemy.orm import Session, sessionmaker

from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING
from controller.wire import PHASE, target_index
from server.models import (
    Event,
    EventKind,
    Label,
    LabelSource,
    SampleChunk,
    SampleGap,
    Subtask,
    Trial,
    TrialStatus,
)
from server.recorder import trial_logs
from server.recorder.errors import LastError
from server.recorder.listener import RecorderListener
from server.recorder.work import EventRow
from server.samples import append_samples, load_samples, record_gap

LOG_WAIT_S = 1.0
"""How long a hole waits for the trial log (flushed every 0.25 s) to catch up, s."""
UNFINISHED = (TrialStatus.ARMED, TrialStatus.RUNNING)
GAP_REASON = "lost: overwritten in the stream before the recorder read it, and not in the trial log"

EventKey = tuple[int | None, int | None, str, Any, Any]


def event_key(trial_id: int | None, seq: Any, kind: str, code: Any, text: Any) -> EventKey:
    """What makes an event the same event (a recovered trial's log repeats stored ones)."""
    return (trial_id, None if seq is None else int(seq), kind, code, text or "")


@dataclass
class TrialState:
    """What the writer knows of one open trial."""

    trial_id: int
    session_id: int | None
    last_seq: int | None = None
    """Newest seq stored or declared lost."""
    pending: list[np.ndarray] = field(default_factory=list)
    """Records not stored yet, oldest first."""
    recovered: bool = False
    """Found unfinished at start-up: events already stored are not stored again."""
    event_keys: set[EventKey] = field(default_factory=set)


class TrialStore:
    """Samples, status and events of the recorder's trials, in the database."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        log_dir: Path,
        listener: RecorderListener,
        errors: LastError,
    ) -> None:
        self.sessions = sessions
        self.log_dir = log_dir
        self.listener = listener
        self.errors = errors
        self.trials: dict[int, TrialState] = {}
        self.events: list[EventRow] = []
        """Rows not stored yet."""
        self.stored_records = 0
        self.recovered_records = 0
        self.gaps_recorded = 0
        self.events_stored = 0
        self.trials_finished = 0

    def state(self, trial_id: int, session_id: int | None = None) -> TrialState:
        """The trial's state, read from the database the first time."""
        state = self.trials.get(trial_id)
        if state is None:
            with self.sessions() as s:
                state = TrialState(trial_id, session_id, stored_last_seq(s, trial_id))
                if session_id is None:
                    query = select(Trial.session_id).where(Trial.id == trial_id)
                    state.session_id = s.scalar(query)
            self.trials[trial_id] = state
        return state

    def forget(self, trial_id: int) -> None:
        self.trials.pop(trial_id, None)

    def flush(self) -> None:
        """Store every pending record and event."""
        for trial_id in list(self.trials):
            if self.trials[trial_id].pending:
                self.flush_trial(trial_id)
        if self.events:
            self.store_events()

    def flush_trial(self, trial_id: int, fill_tail: bool = False) -> None:
        """Store the trial's pending records (with `fill_tail`, also the trial log's records
        after them). On failure they stay pending."""
        state = self.state(trial_id)
        parts, state.pending = state.pending, []
        recs = np.concatenate(parts) if parts else trial_logs.no_records()
        try:
            self.store(state, recs, fill_tail=fill_tail)
        except InputError as exc:  # out of step with the database: re-read where it stands
            with self.sessions() as s:
                state.last_seq = stored_last_seq(s, trial_id)
            self.errors.note(f"trial {trial_id}: {exc}; retrying after the stored seq")
            self.store(state, recs, fill_tail=fill_tail)
        except Exception:
            state.pending = [recs, *state.pending]  # kept for the next flush
            raise

    def store(
        self,
        state: TrialState,
        recs: np.ndarray,
        *,
        fill_tail: bool = False,
        logged: np.ndarray | None = None,
    ) -> int:
        """Append records after the stored ones, filling holes from the trial log (`logged`:
        its records as already read, else read here); gaps that stay are recorded. Returns
        the records stored."""
        if state.last_seq is not None and len(recs):
            recs = recs[recs["seq"].astype(np.int64) > state.last_seq]
        missing = trial_logs.holes(state.last_seq, recs)
        if missing or fill_tail:
            recs = self._fill_from_log(state, recs, missing, fill_tail, logged)
        if not len(recs):
            return 0
        runs = np.split(recs, np.flatnonzero(np.diff(recs["seq"].astype(np.int64)) != 1) + 1)
        prev = state.last_seq
        with self.sessions.begin() as s:
            for run in runs:
                first = int(run["seq"][0])
                if prev is not None and first > prev + 1:
                    record_gap(s, state.trial_id, prev + 1, first - 1, GAP_REASON)
                    self.gaps_recorded += 1
                append_samples(s, state.trial_id, run)
                prev = int(run["seq"][-1])
        state.last_seq = prev
        self.stored_records += len(recs)
        return len(recs)

    def _fill_from_log(
        self,
        state: TrialState,
        recs: np.ndarray,
        missing: list[tuple[int, int]],
        tail: bool,
        logged: np.ndarray | None,
    ) -> np.ndarray:
        """Records of the holes (and, with `tail`, after the newest) from the trial log."""
        need_to = max((b for _, b in missing), default=-1)
        deadline = time.monotonic() + (LOG_WAIT_S if missing and logged is None else 0.0)
        while logged is None:  # a hole: wait a little for the controller's next flush
            found = trial_logs.log_records(self.log_dir, state.trial_id, self.errors.note)
            if len(found) and int(found["seq"][-1]) >= need_to or time.monotonic() > deadline:
                logged = found
            else:
                time.sleep(0.1)
        merged, n_from_log = trial_logs.merge(
            recs, logged, missing, tail=tail, last_seq=state.last_seq
        )
        self.recovered_records += n_from_log
        return merged

    def mark_running(self, trial_id: int) -> None:
        """Armed -> running (once: a trial already running or finished stays)."""
        with self.sessions.begin() as s:
            changed = s.execute(
                update(Trial)
                .where(Trial.id == trial_id, Trial.status == TrialStatus.ARMED)
                .values(status=TrialStatus.RUNNING)
                .execution_options(synchronize_session=False)
            ).rowcount  # type: ignore[attr-defined]
        if changed:
            self.listener.on_trial_update(trial_id, TrialStatus.RUNNING, "driving")

    def finalize(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        """Finish the trial: status, end time, truth labels, detected surface (once: a trial
        already finished is left as it is)."""
        self.store_events()
        state = self.trials.get(trial_id)
        with self.sessions.begin() as s:
            trial = s.get(Trial, trial_id)
            if trial is None or trial.status not in UNFINISHED:
                self.forget(trial_id)
                return
            trial.status = status
            trial.ended_at = datetime.now(UTC)
            samples = load_samples(s, trial_id)
            depth = samples["depth_m"][np.isfinite(samples["depth_m"])]
            trial.max_depth_m = float(depth.max()) if depth.size else None
            trial.incomplete_reason = incomplete_reason(
                status, reason, samples["phase"], trial.max_depth_m, trial.target_depth_m
            )
            if trial.surface_x_m is None:
                contact = np.flatnonzero(samples["phase"] == PHASE.CONTACT)
                if contact.size:
                    trial.surface_x_m = float(samples["x_m"][contact[0]])
            has_truth = s.scalar(
                select(func.count()).where(
                    Label.trial_id == trial_id, Label.source == LabelSource.TRUTH
                )
            )
            if not has_truth:
                for subtask, code in ((Subtask.DRIVING, DRIVING), (Subtask.CONTACT, CONTACT)):
                    onset = truth_onset(samples["truth"], code)
                    if onset is not None:
                        s.add(
                            Label(
                                trial_id=trial_id,
                                subtask=subtask,
                                onset_seq=int(samples["seq"][onset]),
                                onset_t_s=float(samples["t_s"][onset]),
                                source=LabelSource.TRUTH,
                                author="simulation ground truth",
                            )
                        )
            s.add(
                Event(
                    trial_id=trial_id,
                    session_id=trial.session_id if state is None else state.session_id,
                    kind=EventKind.INFO,
                    text=f"trial {status.value}: {reason}"[:500],
                    details={
                        "n_samples": int(len(samples)),
                        "first_seq": int(samples["seq"][0]) if len(samples) else None,
                        "last_seq": int(samples["seq"][-1]) if len(samples) else None,
                        "n_gaps": trial.n_gaps,
                    },
                )
            )
        self.forget(trial_id)  # after the commit: a failed finish can be applied again
        self.trials_finished += 1
        self.listener.on_trial_update(trial_id, status, reason)

    def store_events(self) -> None:
        """Insert the pending event rows (a recovered trial's repeats skipped); on failure
        they stay pending."""
        rows, self.events = self.events, []
        fresh = []
        for row in rows:
            trial_id = row["trial_id"]
            state = self.trials.get(trial_id) if trial_id is not None else None
            if state is not None and state.recovered:
                key = event_key(trial_id, row["seq"], row["kind"].value, row["code"], row["text"])
                if key in state.event_keys:
                    continue
                state.event_keys.add(key)
            fresh.append(row)
        if not fresh:
            return
        try:
            with self.sessions.begin() as s:
                s.execute(insert(Event), fresh)
        except Exception:
            self.events = fresh + self.events
            raise
        self.events_stored += len(fresh)


def incomplete_reason(
    status: TrialStatus,
    reason: str,
    phase: np.ndarray,
    max_depth_m: float | None,
    target_m: float,
) -> str | None:
    """Why a finished trial did not reach the target (aborted, faulted, ended early), in
    words; None when it completed at the target."""
    deepest = f"deepest {1000 * (max_depth_m or 0.0):.1f} of {1000 * target_m:.1f} mm"
    if status is not TrialStatus.COMPLETED:
        why = reason if reason.startswith(status.value) else f"{status.value}: {reason}"
        return f"{why} ({deepest})"
    if target_index(phase) is None:
        return f"ended before the target depth ({deepest})"
    return None


def truth_onset(truth: np.ndarray, code: int) -> int | None:
    """Index of the first record where the ground truth turns into `code` (a change from
    another value; the first record is skipped: the simulation reports the previous attempt's
    state in the cycle a trial is armed)."""
    hits = np.flatnonzero((truth[1:] == code) & (truth[:-1] != code)) + 1
    return int(hits[0]) if hits.size else None


def stored_last_seq(s: Session, trial_id: int) -> int | None:
    """Newest seq the trial has stored or declared lost."""
    ends: Iterable[int | None] = (
        s.scalar(select(func.max(SampleChunk.last_seq)).where(SampleChunk.trial_id == trial_id)),
        s.scalar(select(func.max(SampleGap.last_seq)).where(SampleGap.trial_id == trial_id)),
    )
    known = [int(e) for e in ends if e is not None]
    return max(known) if known else None
