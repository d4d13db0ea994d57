"""The paper's study statistics (Sec. 4.2): per-participant means of a metric per condition, the
population mean with a t-distribution confidence interval, and a one-way repeated-measures ANOVA
across conditions (with Greenhouse-Geisser and Huynh-Feldt epsilons on offer).

    from analysis.statistics import compare_conditions
    c = compare_conditions(values, participants, conditions)   # one entry per trial
    c.summary["C1"].mean, c.summary["C1"].ci_low, c.anova.f, c.anova.p

A participant lacking any condition is either dropped (with a note naming them) or an error,
as the caller chooses: the repeated-measures ANOVA needs every participant in every condition.
Needs numpy and scipy only.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from controller.errors import InputError

FloatArray = NDArray[np.float64]
Missing = Literal["drop", "raise"]


@dataclass(frozen=True, slots=True)
class MeanCI:
    """Sample mean with a two-sided t-distribution confidence interval.

    mean +- t_{(1+confidence)/2, n-1} * sd / sqrt(n); sd with n - 1 in the denominator.
    """

    mean: float
    ci_low: float
    ci_high: float
    half_width: float
    sd: float
    n: int
    confidence: float


@dataclass(frozen=True, slots=True)
class CellTable:
    """Per-participant means of one metric per condition.

    means: shape (participants, conditions), NaN where a participant has no trial in a
    condition; counts: trials behind each cell, same shape.
    """

    participants: tuple[Hashable, ...]
    conditions: tuple[Hashable, ...]
    means: FloatArray
    counts: NDArray[np.int64]

    def complete(self, missing: Missing = "drop") -> tuple[CellTable, tuple[Hashable, ...]]:
        """The table without participants that lack a condition, and who was dropped.

        missing="raise" raises InputError naming the first incomplete participant instead.
        """
        if missing not in ("drop", "raise"):
            raise InputError(f"missing must be 'drop' or 'raise', got {missing!r}")
        empty = self.counts == 0
        bad = empty.any(axis=1)
        if bad.any() and missing == "raise":
            i = int(np.flatnonzero(bad)[0])
            lacks = ", ".join(str(c) for c, e in zip(self.conditions, empty[i], strict=True) if e)
            raise InputError(f"participant {self.participants[i]!r} has no trial in {lacks}")
        keep = ~bad
        table = CellTable(
            participants=tuple(p for p, k in zip(self.participants, keep, strict=True) if k),
            conditions=self.conditions,
            means=self.means[keep],
            counts=self.counts[keep],
        )
        dropped = tuple(p for p, b in zip(self.participants, bad, strict=True) if b)
        return table, dropped


@dataclass(frozen=True, slots=True)
class RMAnova:
    """One-way repeated-measures ANOVA (subjects x conditions, one value per cell).

    F = MS_conditions / MS_error with df1 = k - 1, df2 = (n - 1)(k - 1); p is uncorrected
    (sphericity assumed). epsilon_gg / epsilon_hf scale both dfs for the corrected p_gg / p_hf.
    """

    f: float
    df1: float
    df2: float
    p: float
    ss_conditions: float
    ss_subjects: float
    ss_error: float
    ss_total: float
    partial_eta_squared: float  # SS_conditions / (SS_conditions + SS_error)
    epsilon_gg: float  # Greenhouse-Geisser, in [1/(k-1), 1]
    p_gg: float
    epsilon_hf: float  # Huynh-Feldt, capped at 1
    p_hf: float
    n_subjects: int
    n_conditions: int


@dataclass(frozen=True, slots=True)
class PairedT:
    """Paired t-test between two conditions over participant means; p_bonferroni is p times
    the number of pairs compared, capped at 1; dz is Cohen's d_z = mean(a - b) / sd(a - b)
    (sd with n - 1), the paired effect size, equal to t / sqrt(n)."""

    condition_a: Hashable
    condition_b: Hashable
    mean_difference: float  # mean of (a - b)
    t: float
    df: int
    p: float
    p_bonferroni: float
    dz: float = float("nan")


@dataclass(frozen=True, slots=True)
class ConditionComparison:
    """The paper's analysis of one metric: per-condition population means with CIs over
    participant means, and the repeated-measures ANOVA across conditions."""

    table: CellTable  # complete cases only: what the summary and the ANOVA used
    dropped: tuple[Hashable, ...]  # participants left out for a missing condition
    notes: tuple[str, ...]
    summary: dict[Hashable, MeanCI]
    anova: RMAnova
    pairwise: tuple[PairedT, ...]


def mean_ci(x: ArrayLike, confidence: float = 0.95) -> MeanCI:
    """Mean of x (shape (n,), n >= 2, finite) with its t-distribution confidence interval."""
    a = np.asarray(x, dtype=np.float64).ravel()
    if not 0.0 < confidence < 1.0:
        raise InputError(f"confidence must be in (0, 1), got {confidence}")
    if a.size < 2:
        raise InputError(f"a confidence interval needs at least 2 values, got {a.size}")
    if not np.isfinite(a).all():
        raise InputError("values for the confidence interval are not all finite")
    n = a.size
    mean = float(a.mean())
    sd = float(a.std(ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * sd / np.sqrt(n)
    return MeanCI(mean, mean - half, mean + half, half, sd, n, confidence)


def participant_means(
    values: ArrayLike,
    participants: Sequence[Hashable],
    conditions: Sequence[Hashable],
    condition_order: Sequence[Hashable] | None = None,
) -> CellTable:
    """Per-participant means per condition from long-format data (one entry per trial).

    values: shape (n_trials,), finite; participants, conditions: one label per trial.
    Participants keep their first-seen order; conditions follow condition_order if given
    (every condition must be in it), else their first-seen order.
    """
    y = np.asarray(values, dtype=np.float64).ravel()
    if not len(y) == len(participants) == len(conditions):
        raise InputError(
            f"lengths differ: {len(y)} values, {len(participants)} participants, "
            f"{len(conditions)} conditions"
        )
    if y.size == 0:
        raise InputError("no values")
    bad = np.flatnonzero(~np.isfinite(y))
    if bad.size:
        raise InputError(
            f"value {y[bad[0]]} (trial {bad[0]}: participant {participants[bad[0]]!r}, "
            f"condition {conditions[bad[0]]!r}) is not finite"
        )
    subj = tuple(dict.fromkeys(participants))
    if condition_order is None:
        conds = tuple(dict.fromkeys(conditions))
    else:
        conds = tuple(condition_order)
        unknown = set(conditions) - set(conds)
        if unknown:
            raise InputError(f"conditions not in condition_order: {sorted(map(str, unknown))}")
    si = {s: i for i, s in enumerate(subj)}
    ci = {c: j for j, c in enumerate(conds)}
    rows = np.array([si[p] for p in participants])
    cols = np.array([ci[c] for c in conditions])
    sums = np.zeros((len(subj), len(conds)))
    counts = np.zeros((len(subj), len(conds)), dtype=np.int64)
    np.add.at(sums, (rows, cols), y)
    np.add.at(counts, (rows, cols), 1)
    means = np.full(sums.shape, np.nan)
    np.divide(sums, counts, out=means, where=counts > 0)
    return CellTable(subj, conds, means, counts)


def table_from_dict(
    data: Mapping[Hashable, Mapping[Hashable, float | Sequence[float]]],
    condition_order: Sequence[Hashable] | None = None,
) -> CellTable:
    """Per-participant means from {participant: {condition: value or trial values}}."""
    values: list[float] = []
    subj: list[Hashable] = []
    cond: list[Hashable] = []
    for p, by_condition in data.items():
        for c, v in by_condition.items():
            trials = np.atleast_1d(np.asarray(v, dtype=np.float64)).ravel()
            values.extend(trials.tolist())
            subj.extend([p] * trials.size)
            cond.extend([c] * trials.size)
    table = participant_means(values, subj, cond, condition_order)
    # Participants with no trial at all in some condition must still appear, as missing cells.
    everyone = tuple(data)
    if table.participants != everyone:
        idx = {p: i for i, p in enumerate(table.participants)}
        means = np.full((len(everyone), len(table.conditions)), np.nan)
        counts = np.zeros(means.shape, dtype=np.int64)
        for i, p in enumerate(everyone):
            if p in idx:
                means[i], counts[i] = table.means[idx[p]], table.counts[idx[p]]
        table = CellTable(everyone, table.conditions, means, counts)
    return table


def rm_anova(y: ArrayLike) -> RMAnova:
    """One-way repeated-measures ANOVA of y, shape (n_subjects, k_conditions), all finite.

    SS_total = SS_conditions + SS_subjects + SS_error around the grand mean; the epsilons come
    from the double-centred sample covariance S* of the conditions:
    epsilon_GG = tr(S*)^2 / ((k - 1) tr(S*^2)) (Greenhouse & Geisser 1959, Box 1954),
    epsilon_HF = (n (k - 1) eps_GG - 2) / ((k - 1)(n - 1 - (k - 1) eps_GG)) (Huynh & Feldt 1976).
    """
    a = np.asarray(y, dtype=np.float64)
    if a.ndim != 2:
        raise InputError(f"the ANOVA needs a (subjects, conditions) table, got shape {a.shape}")
    n, k = a.shape
    if n < 2 or k < 2:
        raise InputError(f"the ANOVA needs at least 2 subjects and 2 conditions, got {n} x {k}")
    if not np.isfinite(a).all():
        raise InputError("the ANOVA table has missing or non-finite cells")
    grand = a.mean()
    ss_total = float(((a - grand) ** 2).sum())
    ss_cond = float(n * ((a.mean(axis=0) - grand) ** 2).sum())
    ss_subj = float(k * ((a.mean(axis=1) - grand) ** 2).sum())
    # The residual of the additive subject + condition model, summed directly (no cancellation).
    resid = a - a.mean(axis=0, keepdims=True) - a.mean(axis=1, keepdims=True) + grand
    ss_err = float((resid**2).sum())
    df1, df2 = k - 1, (n - 1) * (k - 1)
    f = _ratio(ss_cond / df1, ss_err / df2)
    centring = np.eye(k) - 1.0 / k
    s_star = centring @ np.cov(a, rowvar=False) @ centring
    tr2 = float(np.sum(s_star * s_star))  # tr(S*^2), S* symmetric
    eps_gg = 1.0 if tr2 == 0.0 else float(np.trace(s_star)) ** 2 / (df1 * tr2)
    hf_den = df1 * (n - 1 - df1 * eps_gg)
    eps_hf = 1.0 if hf_den <= 0.0 else min(1.0, (n * df1 * eps_gg - 2.0) / hf_den)
    return RMAnova(
        f=f,
        df1=float(df1),
        df2=float(df2),
        p=_f_sf(f, df1, df2),
        ss_conditions=ss_cond,
        ss_subjects=ss_subj,
        ss_error=ss_err,
        ss_total=ss_total,
        partial_eta_squared=_ratio(ss_cond, ss_cond + ss_err),
        epsilon_gg=eps_gg,
        p_gg=_f_sf(f, eps_gg * df1, eps_gg * df2),
        epsilon_hf=eps_hf,
        p_hf=_f_sf(f, eps_hf * df1, eps_hf * df2),
        n_subjects=n,
        n_conditions=k,
    )


def pairwise_paired_t(table: CellTable) -> tuple[PairedT, ...]:
    """Paired t-tests between every pair of conditions of a complete table, Bonferroni-adjusted."""
    a = table.means
    if not np.isfinite(a).all():
        raise InputError("pairwise tests need a complete table (drop incomplete participants)")
    n, k = a.shape
    if n < 2:
        raise InputError(f"paired t-tests need at least 2 participants, got {n}")
    pairs = list(combinations(range(k), 2))
    out = []
    for i, j in pairs:
        d = a[:, i] - a[:, j]
        sd = float(d.std(ddof=1))
        mean_d = float(d.mean())
        t = _ratio(mean_d, sd / np.sqrt(n))
        p = 1.0 if np.isnan(t) else float(2.0 * stats.t.sf(abs(t), n - 1))
        p_adj = min(1.0, p * len(pairs))
        dz = _ratio(mean_d, sd)
        out.append(
            PairedT(table.conditions[i], table.conditions[j], mean_d, t, n - 1, p, p_adj, dz)
        )
    return tuple(out)


def condition_means(table: CellTable, confidence: float = 0.95) -> dict[Hashable, MeanCI | None]:
    """Per condition, the mean over the participants who have it, with its t interval.

    Unlike compare_table, a participant lacking another condition still counts here (each
    column uses its own non-missing cells); None where fewer than 2 participants have one.
    """
    out: dict[Hashable, MeanCI | None] = {}
    for j, c in enumerate(table.conditions):
        column = table.means[table.counts[:, j] > 0, j]
        out[c] = mean_ci(column, confidence) if column.size >= 2 else None
    return out


def relative_change(value: float, reference: float) -> float | None:
    """(value - reference) / reference, the change against a reference condition (-0.2 is
    20 % lower); None when the reference is zero or either value is not finite."""
    if not (np.isfinite(value) and np.isfinite(reference)) or reference == 0.0:
        return None
    return float((value - reference) / reference)


def compare_conditions(
    values: ArrayLike,
    participants: Sequence[Hashable],
    conditions: Sequence[Hashable],
    *,
    condition_order: Sequence[Hashable] | None = None,
    missing: Missing = "drop",
    confidence: float = 0.95,
) -> ConditionComparison:
    """The paper's analysis of one metric from long-format trial data (see participant_means).

    Participant means per condition; per condition, the mean over participants with its
    t confidence interval; the repeated-measures ANOVA and Bonferroni-adjusted paired t-tests
    across conditions. Participants lacking a condition are dropped with a note
    (missing="drop") or raise InputError (missing="raise").
    """
    return compare_table(
        participant_means(values, participants, conditions, condition_order),
        missing=missing,
        confidence=confidence,
    )


def compare_table(
    table: CellTable, *, missing: Missing = "drop", confidence: float = 0.95
) -> ConditionComparison:
    """compare_conditions for an already-built table of participant means."""
    complete, dropped = table.complete(missing)
    notes = []
    if dropped:
        notes.append(
            f"dropped {len(dropped)} participant(s) lacking a condition: "
            f"{', '.join(map(str, dropped))}"
        )
    if len(complete.participants) < 2:
        raise InputError(
            f"only {len(complete.participants)} participant(s) have every condition; need 2"
        )
    summary = {
        c: mean_ci(complete.means[:, j], confidence) for j, c in enumerate(complete.conditions)
    }
    return ConditionComparison(
        table=complete,
        dropped=dropped,
        notes=tuple(notes),
        summary=summary,
        anova=rm_anova(complete.means),
        pairwise=pairwise_paired_t(complete),
    )


def _ratio(num: float, den: float) -> float:
    """num / den without a warning: inf for x/0 with x != 0, NaN for 0/0."""
    if den != 0.0:
        return num / den
    return float("nan") if num == 0.0 else float(np.copysign(np.inf, num))


def _f_sf(f: float, df1: float, df2: float) -> float:
    if np.isnan(f):
        return float("nan")
    return float(stats.f.sf(f, df1, df2))


__all__ = [
    "CellTable",
    "ConditionComparison",
    "MeanCI",
    "PairedT",
    "RMAnova",
    "compare_conditions",
    "compare_table",
    "condition_means",
    "mean_ci",
    "pairwise_paired_t",
    "participant_means",
    "relative_change",
    "rm_anova",
    "table_from_dict",
]
