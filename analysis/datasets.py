"""Classifier datasets: labelled trials, their windows, a split by trial, normalisation.

    trials = load_trials("studies/training")            # a study folder (or a database URL)
    data = build_dataset(trials, DatasetConfig(stride=4))
    x, y = data.train.batch(np.arange(128))             # (128, 180) normalised, (128,)
    x_raw = data.train.raw(np.arange(128))              # (128, 60, 3) as the controller sees

A window is the last `window` samples of (v, F_int, F_h) (controller.sources.FEATURES) ending
at one sample, oldest first and flattened time-major, exactly as `SignalWindow.view()` gives
it to the controller; its label is the label of that last sample. Windows never cross the
start of a trial or a gap in its records.

Labels per sample: a simulated trial's ground truth (`truth`); in the database, the onsets
that `server.models.best_labels` picks (manual, then truth, then auto), else the records'
ground truth; a trial file without ground truth gets the automatic suggestions
(`analysis.labels`). Unlabelled trials are left out (and counted).

Which samples: from the start of the trial to RETRACT (the first sample whose phase is
TARGET), as the paper labelled its recordings up to the target depth and as
`analysis.metrics` analyses them; `whole_trial=True` keeps the retract too.

Split: 75/25 by trial (or by participant), never windows of one trial on both sides. A split
of windows (the paper's) leaks: neighbouring windows of one trial share 59 of 60 samples, so
the validation set holds near-copies of training windows and its accuracy measures memory of
those trials, not generalisation to new ones.

Normalisation: per-feature mean and standard deviation over the training part's samples only
(of the features themselves, or of asinh(x / scale) with `transform="asinh"`).
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from analysis.labels import labels_from_onsets, rate_from_times, suggest_onsets
from controller.errors import InputError
from controller.mlp import TRANSFORMS, feature_transform
from controller.sources import FEATURES, parse_features
from controller.subtask import N_CLASSES, NAMES
from controller.trialfile import SUFFIX, read_trial
from controller.wire import target_index

SplitBy = Literal["trial", "participant"]


@dataclass(frozen=True)
class LabelledTrial:
    """One trial with per-sample labels."""

    key: str  # unique: "trials/P01-01-T1.phtrial" (folder) or "db:42"
    participant: str
    condition: str
    rate_hz: float
    records: np.ndarray  # controller.wire.RECORD_DTYPE, every recorded cycle
    labels: np.ndarray  # (n,) int8 subtask codes per sample, -1 unknown
    label_source: str  # truth, manual, auto (or "driving:manual,contact:auto")
    end: int  # analysis end (exclusive): the first RETRACT sample, or n
    digest: str  # SHA-256 of the records' bytes, hex

    @property
    def signals(self) -> np.ndarray:
        """(n, 3) float64 in FEATURES order."""
        return np.stack([self.records[f].astype(np.float64) for f in FEATURES], axis=1)

    @property
    def segment_start(self) -> np.ndarray:
        """(n,) index of the first sample of each sample's run of consecutive seqs."""
        seq = self.records["seq"].astype(np.int64)
        start = np.zeros(seq.size, dtype=np.int64)
        if seq.size > 1:
            jump = np.flatnonzero(np.diff(seq) != 1) + 1
            start[jump] = jump
            np.maximum.accumulate(start, out=start)
        return start


def retract_index(records: np.ndarray) -> int:
    """First sample at or after RETRACT (phase TARGET), or len(records)."""
    end = target_index(records["phase"])
    return len(records) if end is None else end


def _digest(records: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(records).tobytes()).hexdigest()


def _truth_labels(records: np.ndarray) -> np.ndarray | None:
    truth = records["truth"]
    return truth.astype(np.int8) if (truth >= 0).any() else None


def _check_rate(records: np.ndarray, rate_hz: float, key: str) -> float:
    if len(records) >= 2:
        measured = rate_from_times(records["t_s"])
        if abs(measured - rate_hz) > 0.01 * rate_hz:
            raise InputError(f"{key}: records run at {measured:.1f} Hz, the file says {rate_hz}")
    return rate_hz


def labelled_trial(
    records: np.ndarray,
    *,
    key: str,
    participant: str,
    condition: str,
    rate_hz: float,
    labels: np.ndarray | None = None,
    label_source: str = "truth",
    whole_trial: bool = False,
) -> LabelledTrial:
    """A LabelledTrial from records; labels default to the ground truth, else suggestions."""
    if labels is None:
        labels = _truth_labels(records)
        if labels is None:
            onsets = suggest_onsets(records)
            labels = labels_from_onsets(records["t_s"], onsets["driving"], onsets["contact"])
            label_source = "auto"
    return LabelledTrial(
        key=key,
        participant=participant,
        condition=condition,
        rate_hz=float(rate_hz),
        records=records,
        labels=np.asarray(labels, dtype=np.int8),
        label_source=label_source,
        end=len(records) if whole_trial else retract_index(records),
        digest=_digest(records),
    )


def load_folder(path: str | Path, *, whole_trial: bool = False) -> list[LabelledTrial]:
    """Every `.phtrial` of a study folder (its `trials/` subfolder if there is one)."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"{root} is not a folder of trial files")
    folder = root / "trials" if (root / "trials").is_dir() else root
    files = sorted(folder.glob(f"*{SUFFIX}"))
    if not files:
        raise InputError(f"{folder} holds no {SUFFIX} files")
    out = []
    for f in files:
        trial = read_trial(f)
        meta = trial.metadata
        cond = meta.get("condition", {})
        key = str(f.relative_to(root))
        out.append(
            labelled_trial(
                trial.records,
                key=key,
                participant=str(meta.get("participant", "?")),
                condition=str(cond.get("name", "?") if isinstance(cond, dict) else cond),
                rate_hz=_check_rate(trial.records, trial.rate_hz, key),
                whole_trial=whole_trial,
            )
        )
    return out


def load_database(
    url: str,
    *,
    trial_ids: Sequence[int] | None = None,
    whole_trial: bool = False,
    skipped: list[str] | None = None,
) -> list[LabelledTrial]:
    """Completed, valid trials with samples from the trial database (SQLAlchemy URL).

    Labels: `best_labels` onsets, else the records' ground truth; trials with neither are
    skipped (their keys appended to `skipped`). The rate is read from the records' clock.
    """
    from sqlalchemy import select
    from sqlalchemy.orm import selectinload

    from server.db import make_engine, make_sessionmaker
    from server.models import StudySession, Trial, TrialStatus, best_labels
    from server.samples import load_samples

    engine = make_engine(url)
    out: list[LabelledTrial] = []
    try:
        with make_sessionmaker(engine)() as session:
            query = (
                select(Trial)
                .where(
                    Trial.status == TrialStatus.COMPLETED,
                    Trial.invalid.is_(False),
                    Trial.n_samples > 0,
                )
                .options(selectinload(Trial.session).selectinload(StudySession.participant))
                .order_by(Trial.id)
            )
            if trial_ids is not None:
                query = query.where(Trial.id.in_(list(trial_ids)))
            trials = list(session.scalars(query))
            chosen = best_labels(session, [t.id for t in trials])
            for t in trials:
                key = f"db:{t.id}"
                records = load_samples(session, t.id)
                if len(records) < 2:
                    continue
                rate = round(rate_from_times(records["t_s"]))
                onsets: dict[str, float | None] = {"driving": None, "contact": None}
                sources = []
                for subtask, label in sorted(chosen[t.id].items()):
                    if label.onset_seq is not None:
                        hit = np.flatnonzero(records["seq"] >= label.onset_seq)
                        when = float(records["t_s"][hit[0]]) if hit.size else np.inf
                    else:
                        when = float(label.onset_t_s)  # type: ignore[arg-type]
                    onsets[subtask.value] = when
                    sources.append(f"{subtask.value}:{label.source.value}")
                if onsets["driving"] is not None:
                    labels = labels_from_onsets(
                        records["t_s"], onsets["driving"], onsets["contact"]
                    )
                    source = ",".join(sources)
                else:
                    truth = _truth_labels(records)
                    if truth is None:
                        if skipped is not None:
                            skipped.append(key)
                        continue
                    labels, source = truth, "truth"
                out.append(
                    labelled_trial(
                        records,
                        key=key,
                        participant=t.session.participant.code,
                        condition=t.condition_name,
                        rate_hz=rate,
                        labels=labels,
                        label_source=source,
                        whole_trial=whole_trial,
                    )
                )
    finally:
        engine.dispose()
    if not out:
        raise InputError(f"the database at {url} holds no labelled, completed trials")
    return out


def is_database_url(source: str) -> bool:
    return "://" in source


def load_trials(source: str | Path, *, whole_trial: bool = False) -> list[LabelledTrial]:
    """A study folder, or a database URL (anything with '://')."""
    text = str(source)
    if is_database_url(text):
        return load_database(text, whole_trial=whole_trial)
    return load_folder(text, whole_trial=whole_trial)


# ---------------------------------------------------------------------------------- windows


def window_ends(trial: LabelledTrial, window: int, stride: int = 1) -> np.ndarray:
    """Indices of the last sample of every window of this trial (labelled, within the analysis
    part, not crossing a gap), every `stride` samples."""
    if window < 1 or stride < 1:
        raise InputError(f"window and stride must be >= 1, got {window}, {stride}")
    n = trial.end
    if n < window:
        raise InputError(
            f"{trial.key}: {n} samples to analyse, shorter than the {window}-sample window"
        )
    ends = np.arange(window - 1, n, stride, dtype=np.int64)
    ok = trial.labels[ends] >= 0
    ok &= ends - (window - 1) >= trial.segment_start[ends]
    return ends[ok]


def trial_windows(
    trial: LabelledTrial,
    window: int = 60,
    stride: int = 1,
    features: tuple[str, ...] = FEATURES,
) -> tuple[np.ndarray, np.ndarray]:
    """Raw windows (m, window * n_features) float64, time-major, and their labels (m,) int64."""
    ends = window_ends(trial, window, stride)
    sig = trial.signals[:, feature_columns(features)]
    x = np.lib.stride_tricks.sliding_window_view(sig, (window, len(features)))[:, 0]
    return x[ends - (window - 1)].reshape(len(ends), -1).copy(), trial.labels[ends].astype(np.int64)


def check_finite(trial: LabelledTrial) -> None:
    """InputError naming the first non-finite feature sample in the analysed part."""
    sig = trial.signals[: trial.end]
    bad = ~np.isfinite(sig)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise InputError(
            f"{trial.key}: non-finite {FEATURES[j]} at sample {i} (t = "
            f"{float(trial.records['t_s'][i]):.3f} s)"
        )


@dataclass(frozen=True)
class WindowSet:
    """Windows of several trials without copying them: the concatenated raw signals, the index
    of each window's last sample, and the normalisation that `batch` applies."""

    signals: np.ndarray  # (N, n_features) float64, raw features of all trials back to back
    ends: np.ndarray  # (m,) int64 into signals
    labels: np.ndarray  # (m,) int64
    trial: np.ndarray  # (m,) int64 index into `keys`
    keys: tuple[str, ...]
    window: int
    mean: np.ndarray  # (n_features,) of the transformed features
    std: np.ndarray
    transform: str = "standard"
    scale: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.ends.size)

    def raw(self, idx: np.ndarray) -> np.ndarray:
        """Raw windows (k, window, n_features) float64, oldest sample first."""
        e = self.ends[idx]
        return self.signals[e[:, None] + np.arange(-(self.window - 1), 1)]

    def normalise(self, raw: np.ndarray) -> np.ndarray:
        """(k, window, n_features) raw -> (k, window * n_features) float32, transformed and
        standardised."""
        g = feature_transform(raw, self.transform, self.scale)
        return ((g - self.mean) / self.std).astype(np.float32).reshape(raw.shape[0], -1)

    def batch(
        self,
        idx: np.ndarray,
        gains: np.ndarray | None = None,
        offsets: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Normalised windows (k, window * n_features) float32 and labels (k,) for window
        indices; `gains` and `offsets` (k, n_features) multiply, then add to, each window's raw
        features (augmentation)."""
        raw = self.raw(idx)
        if gains is not None:
            raw = raw * gains[:, None, :]
        if offsets is not None:
            raw = raw + offsets[:, None, :]
        return self.normalise(raw), self.labels[idx]

    def class_counts(self) -> list[int]:
        return [int(n) for n in np.bincount(self.labels, minlength=N_CLASSES)]


ASINH_SCALE: tuple[float, float, float] = (1e-3, 0.5, 0.5)
"""asinh scales of (v m/s, F_int N, F_h N): about the smallest meaningful motion and force
(a creeping approach, a hand's tremor), well above the encoder's and the sensors' noise."""


@dataclass(frozen=True)
class DatasetConfig:
    window: int = 60  # samples (paper: 60 = 120 ms at 500 Hz)
    stride: int = 1  # a window ending at every `stride`-th sample (1: every cycle)
    split_by: SplitBy = "trial"
    validation_fraction: float = 0.25
    seed: int = 1  # of the split
    whole_trial: bool = False  # False: up to RETRACT
    transform: str = "standard"  # feature transform before standardising: standard, asinh
    scale: tuple[float, float, float] = ASINH_SCALE  # asinh scale per feature of FEATURES
    features: tuple[str, ...] = FEATURES  # the window's features (a subset, FEATURES order)

    @property
    def columns(self) -> list[int]:
        """Indices of the chosen features in FEATURES (and in `LabelledTrial.signals`)."""
        return feature_columns(self.features)

    @property
    def scale_array(self) -> np.ndarray | None:
        """asinh scale of each chosen feature (None for the standard transform)."""
        if self.transform != "asinh":
            return None
        return np.array(self.scale, dtype=float)[self.columns]

    def __post_init__(self) -> None:
        if parse_features(self.features) != tuple(self.features):
            raise InputError(f"features {list(self.features)} must be in FEATURES order")
        if self.transform not in TRANSFORMS:
            raise InputError(f"unknown feature transform {self.transform!r} ({TRANSFORMS})")
        if not all(np.isfinite(x) and x > 0 for x in self.scale):
            raise InputError(f"asinh scales must be > 0, got {self.scale}")
        if self.window < 1 or self.stride < 1:
            raise InputError(f"window and stride must be >= 1, got {self.window}, {self.stride}")
        if self.split_by not in ("trial", "participant"):
            raise InputError(f"split by 'trial' or 'participant', not {self.split_by!r}")
        if not 0.0 < self.validation_fraction < 1.0:
            raise InputError(
                f"validation fraction must be between 0 and 1, got {self.validation_fraction}"
            )


@dataclass(frozen=True)
class Dataset:
    config: DatasetConfig
    train: WindowSet
    validation: WindowSet
    mean: np.ndarray  # (3,) per feature, from the training part
    std: np.ndarray  # (3,)
    rate_hz: float
    fingerprint: str  # of every trial used (both parts): keys, records, labels
    info: dict[str, Any] = field(default_factory=dict)


def fingerprint(trials: Sequence[LabelledTrial]) -> str:
    """SHA-256 over (key, records SHA-256, labels SHA-256) of every trial, in key order."""
    h = hashlib.sha256()
    for t in sorted(trials, key=lambda t: t.key):
        h.update(t.key.encode("utf-8") + b"\0" + t.digest.encode("ascii") + b"\0")
        h.update(hashlib.sha256(t.labels.tobytes()).hexdigest().encode("ascii") + b"\n")
    return h.hexdigest()


def split_trials(
    trials: Sequence[LabelledTrial], config: DatasetConfig
) -> tuple[list[LabelledTrial], list[LabelledTrial]]:
    """(training, validation) trials: a seeded shuffle of trials or participants, the first
    `validation_fraction` of them (at least one) to validation."""
    group_of = (lambda t: t.key) if config.split_by == "trial" else (lambda t: t.participant)
    groups = sorted({group_of(t) for t in trials})
    if len(groups) < 2:
        raise InputError(
            f"splitting by {config.split_by} needs at least 2 {config.split_by}s, got {len(groups)}"
        )
    order = np.random.default_rng(config.seed).permutation(len(groups))
    n_val = min(len(groups) - 1, max(1, int(round(config.validation_fraction * len(groups)))))
    val_groups = {groups[i] for i in order[:n_val]}
    train = [t for t in trials if group_of(t) not in val_groups]
    val = [t for t in trials if group_of(t) in val_groups]
    return train, val


def feature_columns(features: Sequence[str]) -> list[int]:
    return [FEATURES.index(f) for f in features]


def _window_set(
    trials: Sequence[LabelledTrial], config: DatasetConfig, mean: np.ndarray, std: np.ndarray
) -> WindowSet:
    sigs, ends, labels, which = [], [], [], []
    offset = 0
    cols = config.columns
    for i, t in enumerate(trials):
        e = window_ends(t, config.window, config.stride)
        part = t.signals[: t.end][:, cols]
        sigs.append(part)
        ends.append(e + offset)
        labels.append(t.labels[e].astype(np.int64))
        which.append(np.full(e.size, i, dtype=np.int64))
        offset += part.shape[0]
    return WindowSet(
        signals=np.concatenate(sigs) if sigs else np.zeros((0, len(cols))),
        ends=np.concatenate(ends) if ends else np.zeros(0, np.int64),
        labels=np.concatenate(labels) if labels else np.zeros(0, np.int64),
        trial=np.concatenate(which) if which else np.zeros(0, np.int64),
        keys=tuple(t.key for t in trials),
        window=config.window,
        mean=mean,
        std=std,
        transform=config.transform,
        scale=config.scale_array,
    )


def normalisation(
    trials: Sequence[LabelledTrial], config: DatasetConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and standard deviation of the (transformed) features over the analysed
    samples of these trials."""
    cfg = config or DatasetConfig()
    sig = feature_transform(
        np.concatenate([t.signals[: t.end][:, cfg.columns] for t in trials]),
        cfg.transform,
        cfg.scale_array,
    )
    mean, std = sig.mean(axis=0), sig.std(axis=0)
    if not (std > 0).all():
        flat = [cfg.features[i] for i in np.flatnonzero(~(std > 0))]
        raise InputError(f"feature {flat[0]} is constant in the training data")
    return mean, std


def build_dataset(trials: Sequence[LabelledTrial], config: DatasetConfig) -> Dataset:
    """Split, normalise, index the windows; InputError for anything that cannot train."""
    if not trials:
        raise InputError("no trials to build a dataset from")
    keys = Counter(t.key for t in trials)
    dup = [k for k, n in keys.items() if n > 1]
    if dup:
        raise InputError(f"trial {dup[0]} appears twice")
    rates = sorted({t.rate_hz for t in trials})
    if len(rates) > 1:
        raise InputError(f"trials at different rates ({rates} Hz): train one model per rate")
    for t in trials:
        check_finite(t)
        window_ends(t, config.window, 1)  # every trial is longer than the window
    train, val = split_trials(trials, config)
    mean, std = normalisation(train, config)
    tr = _window_set(train, config, mean, std)
    va = _window_set(val, config, mean, std)
    counts = tr.class_counts()
    for c, n in enumerate(counts):
        if n == 0:
            raise InputError(f"the training part has no windows of class {NAMES[c]!r}")
    if len(va) == 0:
        raise InputError("the validation part has no windows")
    info = {
        "trials": len(trials),
        "train_trials": len(train),
        "validation_trials": len(val),
        "train_windows": len(tr),
        "validation_windows": len(va),
        "train_class_counts": counts,
        "validation_class_counts": va.class_counts(),
        "label_sources": dict(Counter(t.label_source for t in trials)),
        "conditions": sorted({t.condition for t in trials}),
        "participants": len({t.participant for t in trials}),
    }
    return Dataset(
        config=config,
        train=tr,
        validation=va,
        mean=mean,
        std=std,
        rate_hz=rates[0],
        fingerprint=fingerprint(trials),
        info=info,
    )
