"""The recorder against a real shared-memory stream, on SQLite and PostgreSQL.

This test writes the stream itself, with a StreamWriter (the controller's own writer class):
records built seq by seq from a known script, so every stored sample can be checked bit for
bit. It covers sequence continuity, holes filled from the trial log or recorded as gaps,
finishing on the controller's last record, recovery after a restart, and the controller
dying mid-trial. (tests/test_api_e2e.py does the same with the real controller process.)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from controller.stream import StreamWriter, stream_name
from controller.trialfile import TrialWriter
from controller.triallog import log_path
from controller.wire import EVENT_DTYPE, EventKind, TrialPhase, empty_records, encode_text
from server.db import make_sessionmaker
from server.models import (
    Event,
    Label,
    Participant,
    Protocol,
    SessionStatus,
    StudySession,
    Trial,
    TrialStatus,
)
from server.models import EventKind as DbEventKind
from server.recorder import (
    GAP_REASON,
    PhaseChange,
    Recorder,
    RecorderListener,
    routing,
    trial_logs,
    truth_onset,
)
from server.samples import append_samples, load_samples, sample_gaps

FIRST_SEQ = 1000
N = 500  # records in the script; DONE at index DONE_AT, then trailing DONE records
DONE_AT = 450
# (index where a phase starts, phase)
PHASES = [(0, 1), (10, 2), (100, 3), (200, 4), (350, 5), (400, 6), (DONE_AT, 7)]
DRIVING_TRUTH_AT, CONTACT_TRUTH_AT, BACK_TO_DRIVING_AT = 90, 195, 360


def script(trial_id: int) -> np.ndarray:
    """The records of one trial: every field a function of the index, so nothing can be
    mixed up unnoticed."""
    rec = empty_records(N)
    i = np.arange(N)
    rec["seq"] = FIRST_SEQ + i
    rec["t_s"] = (FIRST_SEQ + i) / 500.0
    rec["trial_id"] = trial_id
    rec["x_m"] = 0.1 + i * 2e-4
    rec["f_h_n"] = np.sin(i / 7.0)
    rec["v_mps"] = np.cos(i / 5.0) * 0.01
    phase = np.zeros(N, dtype=np.int8)
    for start, code in PHASES:
        phase[start:] = code
    rec["phase"] = phase
    truth = np.zeros(N, dtype=np.int8)
    truth[DRIVING_TRUTH_AT:] = 1
    truth[CONTACT_TRUTH_AT:] = 2
    truth[BACK_TO_DRIVING_AT:] = 1
    truth[0] = 2  # the simulation reports the previous attempt's state in the first cycle
    rec["truth"] = truth
    rec["label"] = np.where(phase >= 4, 2, np.where(phase >= 3, 1, 0))
    rec["depth_m"] = np.where((phase >= 4) & (phase <= 5), (i - 200) * 4e-5, 0.0)
    return rec


def phase_events(recs: np.ndarray) -> np.ndarray:
    changes = np.flatnonzero(np.diff(recs["phase"].astype(int), prepend=0)) if len(recs) else []
    evs = np.zeros(len(changes), dtype=EVENT_DTYPE)
    for k, i in enumerate(changes):
        evs[k]["seq"] = recs["seq"][i]
        evs[k]["t_s"] = recs["t_s"][i]
        evs[k]["trial_id"] = recs["trial_id"][i]
        evs[k]["value"] = recs["depth_m"][i]
        evs[k]["kind"] = int(EventKind.PHASE)
        evs[k]["code"] = int(recs["phase"][i])
        evs[k]["text"] = encode_text(TrialPhase(int(recs["phase"][i])).name.lower())
    return evs


def publish(
    writer: StreamWriter, recs: np.ndarray, batch: int = 25, pause_s: float = 0.002
) -> None:
    """Write like the controller: each cycle's record, then its events."""
    for start in range(0, len(recs), batch):
        part = recs[start : start + batch]
        writer.write_many(part)
        events = phase_events_between(recs, start, start + len(part))
        if len(events):
            writer.write_events(events)
        time.sleep(pause_s)


def phase_events_between(recs: np.ndarray, start: int, end: int) -> np.ndarray:
    prev = int(recs["phase"][start - 1]) if start > 0 else 0
    window = recs[start:end]
    evs = phase_events(window)
    if len(evs) and start > 0 and int(evs[0]["code"]) == prev:
        evs = evs[1:]
    return evs


class Collect(RecorderListener):
    def __init__(self) -> None:
        self.phases: list[PhaseChange] = []
        self.updates: list[tuple[int, TrialStatus]] = []

    def on_phase(self, change: PhaseChange) -> None:
        self.phases.append(change)

    def on_trial_update(self, trial_id: int, status: TrialStatus, reason: str) -> None:
        self.updates.append((trial_id, status))


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    path = tmp_path / "data"
    (path / "trials").mkdir(parents=True)
    return path


@pytest.fixture
def trial_id(engine: Any) -> int:
    """An armed trial of a running session."""
    with Session(engine) as s, s.begin():
        participant = Participant(code="P01", consented_at=datetime.now(UTC))
        protocol = Protocol(
            name="p", conditions=[{"name": "C1"}], repetitions=1, order_policy="shared", seed=1
        )
        session = StudySession(
            participant=participant,
            protocol=protocol,
            condition_order=["C1"],
            order_seed=1,
            order_inputs={},
            status=SessionStatus.RUNNING,
            station="test",
        )
        trial = Trial(
            session=session,
            slot=0,
            attempt=1,
            condition_name="C1",
            condition={"name": "C1"},
            status=TrialStatus.ARMED,
            target_depth_m=0.005,
        )
        s.add(trial)
        s.flush()
        return int(trial.id)


@pytest.fixture
def make_recorder(engine: Any, data_dir: Path) -> Iterator[Callable[..., Recorder]]:
    made: list[Recorder] = []

    def make(**kwargs: Any) -> Recorder:
        kwargs.setdefault("poll_s", 0.001)
        kwargs.setdefault("flush_s", 0.05)
        recorder = Recorder(make_sessionmaker(engine), data_dir, **kwargs)
        made.append(recorder)
        return recorder

    yield make
    for recorder in made:
        recorder.stop()


@pytest.fixture
def writer(data_dir: Path) -> Iterator[Callable[..., StreamWriter]]:
    made: list[StreamWriter] = []

    def make(capacity: int = 65536) -> StreamWriter:
        w = StreamWriter(stream_name(data_dir), capacity=capacity, event_capacity=max(64, capacity))
        w.write(empty_records(1)[0])  # a first record: the writer is alive
        made.append(w)
        return w

    yield make
    for w in made:
        w.close()


def wait_for(condition: Callable[[], Any], timeout_s: float = 10.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


def attached(recorder: Recorder, w: StreamWriter) -> None:
    """Wait for the recorder to attach, the writer beating meanwhile as a live controller
    does (a segment whose heartbeat is older than 1 s is a dead controller's)."""
    wait_for(lambda: w.beat() or recorder.attached)


def trial_row(engine: Any, trial_id: int) -> Trial:
    with Session(engine) as s:
        trial = s.get(Trial, trial_id)
        assert trial is not None
        s.expunge(trial)
        return trial


def finished(engine: Any, trial_id: int) -> Trial | None:
    trial = trial_row(engine, trial_id)
    return trial if trial.status.finished else None


def stored(engine: Any, trial_id: int) -> np.ndarray:
    with Session(engine) as s:
        return load_samples(s, trial_id)


def write_log(data_dir: Path, trial_id: int, recs: np.ndarray, finish: bool) -> Path:
    path = log_path(data_dir / "trials", trial_id, datetime.now(UTC))
    log = TrialWriter(path, {"kind": "recorded", "trial_id": trial_id}, 500.0)
    log.append(recs)
    if finish:
        log.finish({"outcome": TrialPhase(int(recs["phase"][-1])).name.lower(), "events": []})
    else:
        log.close()
    return path


# ---------------------------------------------------------------------------- tests


def test_truth_onset_skips_a_stale_first_record() -> None:
    truth = np.array([2, 0, 0, 1, 1, 2, 2, 1], dtype=np.int8)
    assert truth_onset(truth, 1) == 3
    assert truth_onset(truth, 2) == 5
    assert truth_onset(np.full(5, -1, dtype=np.int8), 1) is None


def test_every_sample_of_the_trial_is_stored_and_the_trial_finished(
    engine: Any,
    trial_id: int,
    writer: Callable[..., StreamWriter],
    make_recorder: Callable[..., Recorder],
) -> None:
    w = writer()
    listener = Collect()
    recorder = make_recorder(listener=listener)
    recorder.start()
    attached(recorder, w)
    recorder.open_trial(trial_id, None)
    other = script(trial_id + 100)[:50]  # records of a trial nobody opened: not stored
    other["seq"] += 5000
    recs = script(trial_id)
    publish(w, recs)
    done = wait_for(lambda: finished(engine, trial_id))
    seen = [c for c in listener.phases if c.text != "attached"]  # the first: where it was
    assert listener.phases[0].text == "attached" and listener.phases[0].phase == 0
    publish(w, other)
    recorder.sync()
    assert done.status is TrialStatus.COMPLETED and done.ended_at is not None
    got = stored(engine, trial_id)
    expected = recs[: DONE_AT + 1]  # up to the controller's last record, nothing after it
    assert got.tobytes() == expected.tobytes()
    assert done.n_samples == DONE_AT + 1 and done.n_gaps == 0
    assert done.surface_x_m == pytest.approx(float(recs["x_m"][200]))
    with Session(engine) as s:
        labels = {lab.subtask.value: lab for lab in s.scalars(select(Label))}
        events = list(s.scalars(select(Event).where(Event.trial_id == trial_id)))
    assert labels["driving"].onset_seq == FIRST_SEQ + DRIVING_TRUTH_AT
    assert labels["contact"].onset_seq == FIRST_SEQ + CONTACT_TRUTH_AT
    assert labels["contact"].onset_t_s == pytest.approx(recs["t_s"][CONTACT_TRUTH_AT])
    assert {lab.source.value for lab in labels.values()} == {"truth"}
    phases = [e.code for e in events if e.kind is DbEventKind.PHASE]
    assert phases == [code for _, code in PHASES]
    assert [c.phase for c in seen] == [code for _, code in PHASES]
    assert [c.seq for c in seen] == [FIRST_SEQ + i for i, _ in PHASES]
    assert all(c.event_mono_ns is not None and c.trial_id == trial_id for c in seen)
    assert listener.updates == [(trial_id, TrialStatus.RUNNING), (trial_id, TrialStatus.COMPLETED)]
    assert trial_id not in recorder.open_trials


def _finish_text(engine: Any, trial_id: int) -> str:
    with Session(engine) as s:
        texts = [
            e.text
            for e in s.scalars(select(Event).where(Event.trial_id == trial_id))
            if e.kind is DbEventKind.INFO and e.text.startswith("trial ")
        ]
    assert len(texts) == 1, texts
    return texts[0]


def test_a_trial_finishes_only_once_its_late_phase_event_is_in(
    engine: Any,
    trial_id: int,
    writer: Callable[..., StreamWriter],
    make_recorder: Callable[..., Recorder],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The controller publishes a cycle's record before its events, and the reader may see
    them a poll apart: the trial's last record waits for its phase event (the reason, and a
    finished trial has its events stored)."""
    monkeypatch.setattr(routing, "FINISH_WAIT_S", 30.0)
    w = writer()
    recorder = make_recorder()
    recorder.start()
    attached(recorder, w)
    recorder.open_trial(trial_id, None)
    recs = script(trial_id)
    evs = phase_events(recs)
    w.write_many(recs)
    w.write_events(evs[:-1])  # everything but DONE's event
    wait_for(lambda: trial_row(engine, trial_id).status is TrialStatus.RUNNING)
    recorder.sync()
    time.sleep(0.2)  # many polls
    assert finished(engine, trial_id) is None
    last = evs[-1:].copy()
    last["text"] = encode_text("done: retracted 6.0 mm")
    w.write_events(last)
    done = wait_for(lambda: finished(engine, trial_id))
    assert done.status is TrialStatus.COMPLETED
    assert _finish_text(engine, trial_id) == "trial completed: done: retracted 6.0 mm"
    with Session(engine) as s:
        codes = [
            e.code
            for e in s.scalars(select(Event).where(Event.trial_id == trial_id))
            if e.kind is DbEventKind.PHASE
        ]
    assert codes == [code for _, code in PHASES]


def test_a_trial_whose_phase_event_never_comes_finishes_after_the_wait(
    engine: Any,
    trial_id: int,
    writer: Callable[..., StreamWriter],
    make_recorder: Callable[..., Recorder],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(routing, "FINISH_WAIT_S", 0.3)
    w = writer()
    recorder = make_recorder()
    recorder.start()
    attached(recorder, w)
    recorder.open_trial(trial_id, None)
    recs = script(trial_id)
    w.write_many(recs)
    w.write_events(phase_events(recs)[:-1])
    started = time.monotonic()
    done = wait_for(lambda: finished(engine, trial_id))
    assert time.monotonic() - started >= 0.3
    assert done.status is TrialStatus.COMPLETED and done.n_samples == DONE_AT + 1
    assert _finish_text(engine, trial_id) == "trial completed: done"  # the phase's name


@pytest.mark.parametrize("with_log", [True, False], ids=["log-fills-the-hole", "gap-recorded"])
def test_records_lost_in_the_ring_come_from_the_trial_log_or_are_a_recorded_gap(
    engine: Any,
    trial_id: int,
    data_dir: Path,
    writer: Callable[..., StreamWriter],
    make_recorder: Callable[..., Recorder],
    with_log: bool,
) -> None:
    w = writer(capacity=64)
    recorder = make_recorder()
    recorder.start()
    attached(recorder, w)
    recorder.open_trial(trial_id, None)
    recs = script(trial_id)
    if with_log:
        write_log(data_dir, trial_id, recs[: DONE_AT + 1], finish=True)
    publish(w, recs[:20])
    wait_for(lambda: recorder.records_read >= 20)
    w.write_many(recs[20:400])  # 380 records into a 64-record ring: 316 are overwritten unread
    publish(w, recs[400:])
    done = wait_for(lambda: finished(engine, trial_id))
    got = stored(engine, trial_id)
    with Session(engine) as s:
        gaps = [(g.first_seq, g.last_seq, g.reason) for g in sample_gaps(s, trial_id)]
    assert recorder.lost >= 316
    if with_log:
        assert got.tobytes() == recs[: DONE_AT + 1].tobytes()
        assert gaps == [] and done.n_gaps == 0
    else:
        assert gaps and all(reason == GAP_REASON for _, _, reason in gaps)
        covered = set(got["seq"].tolist())
        for a, b, _ in gaps:
            assert covered.isdisjoint(range(a, b + 1))
            covered |= set(range(a, b + 1))
        assert covered == set(range(FIRST_SEQ, FIRST_SEQ + DONE_AT + 1))
        assert done.n_gaps == len(gaps) and done.n_samples == len(got)
        kept = recs[np.isin(recs["seq"], got["seq"])]
        assert got.tobytes() == kept.tobytes()  # what was stored is exactly what was written
    assert done.status is TrialStatus.COMPLETED


def test_restart_recovers_the_tail_from_the_trial_log(
    engine: Any, trial_id: int, data_dir: Path, make_recorder: Callable[..., Recorder]
) -> None:
    recs = script(trial_id)
    with Session(engine) as s, s.begin():  # what the server stored before it was killed
        append_samples(s, trial_id, recs[:120])
        s.get(Trial, trial_id).status = TrialStatus.RUNNING  # type: ignore[union-attr]
    write_log(data_dir, trial_id, recs[: DONE_AT + 1], finish=True)
    listener = Collect()
    make_recorder(listener=listener).start()  # no stream at all: the log is all there is
    done = wait_for(lambda: finished(engine, trial_id))
    assert done.status is TrialStatus.COMPLETED
    assert stored(engine, trial_id).tobytes() == recs[: DONE_AT + 1].tobytes()
    assert done.n_gaps == 0
    with Session(engine) as s:
        texts = list(s.scalars(select(Event.text).where(Event.trial_id == trial_id)))
    assert any(t.startswith(f"recovered {DONE_AT + 1 - 120} samples") for t in texts)
    assert listener.updates == [(trial_id, TrialStatus.COMPLETED)]


def test_recovery_reads_a_growing_log_once(
    engine: Any,
    trial_id: int,
    data_dir: Path,
    make_recorder: Callable[..., Recorder],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A controller still writing the trial log while the server starts: the recovery's
    reading may be older than the file. What it stores and the outcome it decides come from
    one reading, so a trial is never finished from a later reading with none of its samples
    (seen once in the full suite before the fix)."""

    recs = script(trial_id)
    path = write_log(data_dir, trial_id, recs[: DONE_AT + 1], finish=True)
    real = trial_logs.read_trial
    calls: list[int] = []

    def growing(p: Any) -> Any:  # the first reading sees the file before its first flush
        calls.append(1)
        trial = real(p)
        if len(calls) == 1:
            trial.records, trial.trailer = trial.records[:0], {}
        return trial

    monkeypatch.setattr(trial_logs, "read_trial", growing)
    make_recorder(recovery_attach_s=0.3).start()
    done = wait_for(lambda: finished(engine, trial_id))
    got = stored(engine, trial_id)
    assert path.exists() and calls
    # Either way, no samples and a COMPLETED trial never go together.
    assert not (done.status is TrialStatus.COMPLETED and len(got) == 0)
    # That reading had no outcome and no controller came back: faulted, with every sample the
    # log holds by then.
    assert done.status is TrialStatus.FAULTED
    assert got.tobytes() == recs[: DONE_AT + 1].tobytes()


def test_restart_with_an_unfinished_log_and_no_controller_faults_the_trial(
    engine: Any, trial_id: int, data_dir: Path, make_recorder: Callable[..., Recorder]
) -> None:
    recs = script(trial_id)
    write_log(data_dir, trial_id, recs[:300], finish=False)  # the controller died too
    make_recorder(recovery_attach_s=0.3).start()
    done = wait_for(lambda: finished(engine, trial_id))
    assert done.status is TrialStatus.FAULTED
    assert stored(engine, trial_id).tobytes() == recs[:300].tobytes()
    with Session(engine) as s:
        texts = list(s.scalars(select(Event.text).where(Event.trial_id == trial_id)))
    assert any("no controller came back" in t for t in texts)


def test_a_controller_that_dies_mid_trial_faults_it_with_what_arrived(
    engine: Any,
    trial_id: int,
    writer: Callable[..., StreamWriter],
    make_recorder: Callable[..., Recorder],
) -> None:
    w = writer()
    recorder = make_recorder()
    recorder.start()
    attached(recorder, w)
    recorder.open_trial(trial_id, None)
    recs = script(trial_id)
    publish(w, recs[:260])
    wait_for(lambda: recorder.records_read >= 261)
    recorder.controller_exited("controller process killed by SIGKILL")
    done = wait_for(lambda: finished(engine, trial_id))
    assert done.status is TrialStatus.FAULTED
    assert stored(engine, trial_id).tobytes() == recs[:260].tobytes()
    with Session(engine) as s:
        texts = list(s.scalars(select(Event.text).where(Event.trial_id == trial_id)))
    assert "trial faulted: controller process killed by SIGKILL" in texts


def test_stop_writes_everything_queued(
    engine: Any,
    trial_id: int,
    writer: Callable[..., StreamWriter],
    make_recorder: Callable[..., Recorder],
) -> None:
    w = writer()
    recorder = make_recorder(flush_s=60.0)  # nothing would be written before stop
    recorder.start()
    attached(recorder, w)
    recorder.open_trial(trial_id, None)
    recs = script(trial_id)[:300]
    publish(w, recs)
    recorder.stop()
    assert stored(engine, trial_id).tobytes() == recs.tobytes()
    assert trial_row(engine, trial_id).status is TrialStatus.RUNNING  # still open: recoverable


def test_another_stations_unfinished_trial_is_left_alone(
    engine: Any, trial_id: int, data_dir: Path, make_recorder: Callable[..., Recorder]
) -> None:
    recs = script(trial_id)
    write_log(data_dir, trial_id, recs[: DONE_AT + 1], finish=True)
    recorder = make_recorder(station="elsewhere", recovery_attach_s=0.2)
    recorder.start()  # the trial's session runs on station "test", sharing the database
    time.sleep(0.5)
    assert recorder.sync()
    assert trial_row(engine, trial_id).status is TrialStatus.ARMED
    assert len(stored(engine, trial_id)) == 0 and trial_id not in recorder.open_trials


# ---------------------------------------------------------------------------- the seams


def test_a_finish_that_failed_is_applied_again_whole(
    engine: Any, trial_id: int, data_dir: Path, tmp_path: Path
) -> None:
    """The writer applies an item whole or leaves it appliable: a finish whose database was
    gone keeps its samples pending, and the same item applied again stores and finishes."""
    from server.db import make_engine
    from server.recorder.errors import LastError
    from server.recorder.open_trials import OpenTrials
    from server.recorder.recovery import Recovery
    from server.recorder.store import TrialStore
    from server.recorder.work import FinishTrial, OpenTrial, Records
    from server.recorder.writer import Writer

    listener = Collect()
    good = make_sessionmaker(engine)
    store = TrialStore(good, data_dir / "trials", listener, LastError())
    writer = Writer(store, Recovery(good, store, OpenTrials(), "test"), flush_s=60.0)
    recs = script(trial_id)[: DONE_AT + 1]
    writer.apply(OpenTrial(trial_id, None))
    writer.apply(Records(trial_id, recs))
    finish = FinishTrial(trial_id, TrialStatus.COMPLETED, "done")
    gone = make_engine(f"sqlite:///{tmp_path / 'empty.db'}")
    store.sessions = make_sessionmaker(gone)
    with pytest.raises(OperationalError):  # an empty database: no tables
        writer.apply(finish)
    gone.dispose()
    assert trial_row(engine, trial_id).status is TrialStatus.ARMED and not listener.updates
    store.sessions = good
    assert writer.apply(finish)  # the same item, again
    done = trial_row(engine, trial_id)
    assert done.status is TrialStatus.COMPLETED and done.n_samples == len(recs)
    assert stored(engine, trial_id).tobytes() == recs.tobytes()
    assert listener.updates == [(trial_id, TrialStatus.COMPLETED)]
    writer.apply(finish)  # a third time: finished already, nothing changes
    assert listener.updates == [(trial_id, TrialStatus.COMPLETED)]


def test_open_trials_are_shared_state_with_one_running_mark_per_opening() -> None:
    from server.recorder.open_trials import OpenTrials

    trials = OpenTrials()
    trials.recovered([(3, 30), (4, None)])
    assert trials.ids == {3, 4} and trials.unconfirmed() == [3, 4] and trials.session_of(3) == 30
    trials.open(5, 50)
    assert trials.first_running(5) and not trials.first_running(5)
    trials.discard(5)
    trials.open(5, 50)  # armed again after a failed arm: its running is news again
    assert trials.first_running(5)
    trials.close(3)
    assert trials.unconfirmed() == [4] and 3 not in trials
    assert trials.close_all() == [4, 5] and not trials and trials.unconfirmed() == []


def test_phases_come_from_whichever_of_record_or_event_is_first() -> None:
    from server.recorder.clock import ClockMap
    from server.recorder.phases import PhaseTracker

    changes: list[PhaseChange] = []
    clock = ClockMap(time_scale=2.0)
    tracker = PhaseTracker(clock, changes.append)
    recs = script(9)
    clock.observe(5_000_000_000, float(recs["t_s"][0]))
    tracker.phase_event(9, 2, int(recs["seq"][10]), float(recs["t_s"][10]), 0.0, 1, "armed")
    tracker.records(recs[:150], seen_ns=2)  # ARMED again in the records: no second change
    assert [(c.phase, c.previous, c.text) for c in changes] == [(2, 0, "armed"), (3, 2, "")]
    assert changes[0].event_mono_ns == clock.mono_ns(float(recs["t_s"][10]))
    assert tracker.armed_t_s == float(recs["t_s"][10]) and tracker.label == 1
    tracker.records(recs[150:], seen_ns=3)
    assert [c.phase for c in changes] == [code for _, code in PHASES][1:]
    tracker.reset()
    tracker.seed(recs[:50])  # attaching: where the stream is, no change reported
    assert (tracker.phase, len(changes)) == (2, len(PHASES) - 1)
    assert tracker.current(recs[49]).previous == -1


def test_a_trial_finished_while_storage_is_down_is_finished_once_it_is_back(
    engine: Any,
    trial_id: int,
    writer: Callable[..., StreamWriter],
    make_recorder: Callable[..., Recorder],
    tmp_path: Path,
) -> None:
    """Issue 15, failure 1: a database that refuses writes (here: one without tables, which
    fails fast like a full disk or a read-only file) when the controller faults the trial.
    The recorder keeps the finish and applies it again: the trial ends `faulted`, with every
    sample, as soon as the database is back; meanwhile `storage()` says it is down."""
    from server.db import make_engine

    listener = Collect()
    recorder = make_recorder(listener=listener)
    recorder.start()
    w = writer()
    attached(recorder, w)
    recorder.open_trial(trial_id, None)
    recs = script(trial_id)[: DONE_AT + 1]
    recs["phase"][-1] = int(TrialPhase.FAULTED)
    wait_for(lambda: recorder.sync(timeout_s=1.0))
    good = recorder.writer.store.sessions
    gone = make_engine(f"sqlite:///{tmp_path / 'no-tables.db'}")
    recorder.writer.store.sessions = make_sessionmaker(gone)  # storage fails mid-trial
    publish(w, recs)
    wait_for(lambda: not recorder.storage()["ok"])
    time.sleep(1.0)  # the finish was attempted (and failed) meanwhile
    down = recorder.storage()
    assert down["since"] and down["error"] and down["waiting_items"] + down["waiting_records"]
    assert trial_row(engine, trial_id).status is TrialStatus.ARMED
    recorder.writer.store.sessions = good  # storage back
    done = wait_for(lambda: finished(engine, trial_id), timeout_s=10.0)
    gone.dispose()
    assert done.status is TrialStatus.FAULTED and done.ended_at is not None
    assert stored(engine, trial_id).tobytes() == recs.tobytes()
    assert listener.updates[-1] == (trial_id, TrialStatus.FAULTED)
    assert wait_for(lambda: recorder.storage()["ok"])
