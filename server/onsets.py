"""Where a label's onset falls in a trial's stored records (the labels and metrics routes).

A label has an onset time (`onset_t_s`, the records' controller clock) and, when it was set
on a record, that record's seq; the seq wins when both are there.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy.orm import Session

from server.errors import Conflict
from server.models import Label, Trial
from server.samples import load_samples

ONSET_TOLERANCE_S = 1e-6
"""A record counts as at or after an onset if its t_s is no more than this before it (the
importer's tolerance: float sums make 0.548 come out as 0.5480000000000004), s."""


def recorded(s: Session, trial: Trial) -> np.ndarray:
    """The trial's stored records; Conflict when it has none (nothing to label or measure)."""
    records = load_samples(s, trial.id)
    if len(records) == 0:
        raise Conflict(
            f"trial {trial.id} has no recorded samples ({trial.status.value}): "
            "there is nothing to label"
        )
    return records


def onset_index(records: np.ndarray, label: Label) -> int:
    """Index of the first record at or after the label's onset (by seq when it has one)."""
    if label.onset_seq is not None:
        return int(np.searchsorted(records["seq"], label.onset_seq))
    assert label.onset_t_s is not None  # the table's CHECK: one of the two is given
    return int(np.searchsorted(records["t_s"], label.onset_t_s - ONSET_TOLERANCE_S))


def seq_at(records: np.ndarray, t_s: float) -> int | None:
    """Seq of the first record at or after `t_s` (s), None past the end."""
    i = int(np.searchsorted(records["t_s"], t_s - ONSET_TOLERANCE_S))
    return int(records["seq"][i]) if i < len(records) else None


def onset_s(label: Label, records: np.ndarray) -> float:
    """The label's onset time, s (from its record when it has only a seq)."""
    if label.onset_t_s is not None:
        return float(label.onset_t_s)
    i = min(onset_index(records, label), len(records) - 1)
    return float(records["t_s"][i])
