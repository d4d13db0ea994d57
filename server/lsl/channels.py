"""The data stream `phrilab`: one float32 sample per loop cycle, its channels and their units.

    CHANNELS[4].label, CHANNELS[4].unit     # "F_h", "N"
    arms = ArmTimes()
    block = samples(records, arms)          # (n, len(CHANNELS)) float32, in CHANNELS order

Units and meanings come from the export's data dictionary (server.dictionary.SAMPLES), so the
LSL stream, the database export and the docs say the same. Integer codes (subtask, phase,
trial, cycle) are exact in float32 up to 2^24; the cycle counter wraps there (CYCLE_WRAP).
"""

from __future__ import annotations

from typing import Final, NamedTuple

import numpy as np

from server.dictionary import SAMPLES

DATA_NAME: Final = "phrilab"
DATA_TYPE: Final = "pHRI"
CYCLE_WRAP: Final = 1 << 24
"""The `cycle` channel is the record's seq modulo this (float32 holds integers exactly up to
2^24): it wraps every 16 777 216 cycles, 4.66 h at 1 kHz."""
ARM_FIELD: Final = "t_since_arm_s"
"""Not a record field: t_s minus the t_s of the trial's first record (as the export has it)."""


class Channel(NamedTuple):
    """One channel of the data stream."""

    label: str
    """The LSL channel label (the paper's symbol where there is one)."""
    field: str
    """The record field it carries (controller.wire.RECORD_DTYPE), or ARM_FIELD."""
    kind: str
    """The channel's type in the stream's XML description (XDF meta-data style)."""

    @property
    def unit(self) -> str:
        return SAMPLES[self.field][0]

    @property
    def meaning(self) -> str:
        return SAMPLES[self.field][1]


CHANNELS: Final = (
    Channel("t_since_arm", ARM_FIELD, "Time"),
    Channel("x", "x_m", "Position"),
    Channel("v", "v_mps", "Velocity"),
    Channel("v_ref", "v_ref_mps", "Velocity"),
    Channel("F_h", "f_h_n", "Force"),
    Channel("F_int", "f_int_n", "Force"),
    Channel("m", "m", "Parameter"),
    Channel("b", "b_nspm", "Parameter"),
    Channel("alpha", "alpha", "Parameter"),
    Channel("p_idle", "p_idle", "Probability"),
    Channel("p_driving", "p_driving", "Probability"),
    Channel("p_contact", "p_contact", "Probability"),
    Channel("subtask_raw", "raw_label", "Label"),
    Channel("subtask", "label", "Label"),
    Channel("depth", "depth_m", "Position"),
    Channel("phase", "phase", "Label"),
    Channel("trial", "trial_id", "Label"),
    Channel("cycle", "seq", "Counter"),
)
"""In sample order. `trial` is the database trial id (0: none); `cycle` is seq mod 2^24."""

LABELS: Final = tuple(c.label for c in CHANNELS)


class ArmTimes:
    """The controller time each record's trial was armed (its first record), across reads.

    A trial's first record is where the trial id changes; `seed` learns the current trial's
    from the history the ring still holds when a reader attaches mid-trial."""

    def __init__(self) -> None:
        self.trial_id = 0
        self.armed_t_s = float("nan")

    def seed(self, recs: np.ndarray) -> None:
        """What the ring held at attach (oldest first): the newest trial's first record."""
        if not len(recs):
            return
        tid = recs["trial_id"]
        last = tid[-1]
        before = np.flatnonzero(tid != last)
        first = int(before[-1]) + 1 if before.size else 0
        # a trial older than the whole ring: its arm time is not known
        known = before.size > 0
        self.trial_id = int(last)
        self.armed_t_s = float(recs["t_s"][first]) if known else float("nan")

    def since_arm(self, recs: np.ndarray) -> np.ndarray:
        """t_s minus the arm time of each record's trial, s (NaN with no trial); (n,) float64."""
        tid = recs["trial_id"].astype(np.int64)
        t = recs["t_s"]
        new = np.empty(len(tid), dtype=bool)
        new[0] = tid[0] != self.trial_id
        new[1:] = tid[1:] != tid[:-1]
        run = np.cumsum(new)  # 0: the run continuing from the previous read
        arm = np.concatenate(([self.armed_t_s], t[new]))[run]
        out = np.where(tid != 0, t - arm, np.nan)
        self.trial_id = int(tid[-1])
        self.armed_t_s = float(arm[-1])
        return out


def samples(recs: np.ndarray, arms: ArmTimes) -> np.ndarray:
    """The data stream's samples of `recs` (seq order): (n, len(CHANNELS)) float32."""
    out = np.empty((len(recs), len(CHANNELS)), dtype=np.float32)
    if not len(recs):
        return out
    for i, ch in enumerate(CHANNELS):
        if ch.field == ARM_FIELD:
            out[:, i] = arms.since_arm(recs)
        elif ch.field == "seq":
            out[:, i] = recs["seq"] % CYCLE_WRAP
        else:
            out[:, i] = recs[ch.field]
    return out
