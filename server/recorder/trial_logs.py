"""The controller's trial logs (`DATA/trials/trial-<id>-*.phtrial`) as the recorder's second
source: records the stream lost, and what a trial did while the server was down."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from controller.errors import InputError
from controller.trialfile import TrialFile, read_trial
from controller.triallog import find_log
from controller.wire import PHASE, RECORD_DTYPE, EventKind
from server.models import EVENT_KIND_FROM_WIRE
from server.recorder.work import EventRow, event_row


def no_records() -> np.ndarray:
    return np.zeros(0, dtype=RECORD_DTYPE)


def read_log(
    log_dir: Path, trial_id: int, on_error: Callable[[str], None]
) -> tuple[Path | None, TrialFile | None]:
    """The trial's log file and its content (None, None without one; path, None if it cannot
    be read, the reason passed to `on_error`)."""
    path = find_log(log_dir, trial_id)
    if path is None:
        return None, None
    try:
        return path, read_trial(path)
    except (InputError, OSError) as exc:
        on_error(f"trial log {path.name}: {exc}")
        return path, None


def log_records(log_dir: Path, trial_id: int, on_error: Callable[[str], None]) -> np.ndarray:
    """The trial's records in its trial log, up to its finishing record (empty if none)."""
    _, trial = read_log(log_dir, trial_id, on_error)
    return no_records() if trial is None else trial_records(trial, trial_id)


def trial_records(trial: TrialFile, trial_id: int) -> np.ndarray:
    """The trial's records in a trial log, up to its finishing record."""
    recs = trial.records[trial.records["trial_id"] == trial_id]
    done = np.flatnonzero(recs["phase"] >= PHASE.DONE)
    return recs[: done[0] + 1] if done.size else recs


def holes(last_seq: int | None, recs: np.ndarray) -> list[tuple[int, int]]:
    """Missing seq ranges (inclusive): after `last_seq` and inside `recs`."""
    if not len(recs):
        return []
    seq = recs["seq"].astype(np.int64)
    found = []
    if last_seq is not None and int(seq[0]) > last_seq + 1:
        found.append((last_seq + 1, int(seq[0]) - 1))
    for i in np.flatnonzero(np.diff(seq) > 1):
        found.append((int(seq[i]) + 1, int(seq[i + 1]) - 1))
    return found


def merge(
    recs: np.ndarray,
    logged: np.ndarray,
    missing: list[tuple[int, int]],
    *,
    tail: bool,
    last_seq: int | None,
) -> tuple[np.ndarray, int]:
    """`recs` with the logged records of the `missing` ranges (and, with `tail`, every logged
    record after the newest known one) merged in, in seq order, each seq once; and how many
    came from the log."""
    if not len(logged):
        return recs, 0
    seqs = logged["seq"].astype(np.int64)
    want = np.zeros(len(logged), dtype=bool)
    for a, b in missing:
        want |= (seqs >= a) & (seqs <= b)
    top = max(int(recs["seq"][-1]) if len(recs) else -1, -1 if last_seq is None else last_seq)
    if tail:
        want |= seqs > top
    if not want.any():
        return recs, 0
    merged = np.concatenate([recs, logged[want]])
    merged = merged[np.argsort(merged["seq"], kind="stable")]
    keep = np.concatenate(([True], np.diff(merged["seq"].astype(np.int64)) > 0))
    return merged[keep], int(want.sum())


def log_event_row(ev: dict[str, Any], trial_id: int, session_id: int | None) -> EventRow:
    """An event of a trial log's trailer as an events-table row."""
    kind = EVENT_KIND_FROM_WIRE[EventKind[str(ev.get("kind", "info")).upper()]]
    return event_row(
        kind,
        ev.get("text"),
        trial_id=trial_id,
        session_id=session_id,
        seq=ev.get("seq"),
        t_s=ev.get("t_s"),
        code=ev.get("code"),
        value=ev.get("value"),
        details={"from": "trial log"},
    )
