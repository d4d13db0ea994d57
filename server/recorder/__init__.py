"""The recorder: the controller's shared-memory stream -> the trial database.

    recorder = Recorder(sessionmaker, data_dir, listener=my_listener)
    recorder.start()
    recorder.open_trial(trial_id, session_id)   # before arming the controller
    recorder.stop()                             # last read, everything written

Two threads, so database writes never delay what the participant sees, each owning its own
state (`reader.Reader`, `writer.Writer`); they share only the work queue (`work`) and the
open trials (`open_trials`):

- the **reader** (`reader`) polls the stream every `poll_s` (2 ms), through a
  `server.follower.StreamFollower`: events first, then records. It routes the records of open
  trials to the writer (`routing`), finds phase changes (`phases`, from whichever of record or
  event shows them first) and hands them at once to a listener (`listener`: the prompt page,
  the operator console), with the event's time mapped onto CLOCK_MONOTONIC (`clock`);
- the **writer** (`writer`) stores them (`store`): samples in chunks about every `flush_s`
  (0.5 s) with `server.samples.append_samples`, events in the events table, the trial's status
  as its phases pass, and finishes the trial on the record whose phase is done/aborted/faulted
  (end time, sample count, ground-truth onsets as `truth` labels, the detected surface).

Sequence continuity: records of a trial must follow each other seq by seq. A hole (records
overwritten in the ring before the reader got them) is filled from the controller's trial log
(`trial_logs`, `DATA/trials/trial-<id>-*.phtrial`) when it has them, else recorded as a gap
with its reason. At start-up, trials the database still shows armed or running (the server
was killed) are recovered (`recovery`): their missing tail comes from the trial log, and they
are finished from it; one the controller no longer runs and whose log never finished is
marked faulted.

The controller's trial id is the database trial id (`trials.controller_trial_id` = `id`).
"""

from server.recorder.clock import ClockMap
from server.recorder.listener import PhaseChange, RecorderListener
from server.recorder.recorder import FLUSH_S, POLL_S, RECOVERY_ATTACH_S, Recorder
from server.recorder.store import GAP_REASON, truth_onset

__all__ = [
    "FLUSH_S",
    "GAP_REASON",
    "POLL_S",
    "RECOVERY_ATTACH_S",
    "ClockMap",
    "PhaseChange",
    "Recorder",
    "RecorderListener",
    "truth_onset",
]
