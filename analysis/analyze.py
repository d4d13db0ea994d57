"""Study analysis: from a study's trials to the paper's statistics, tables and figures.

    phrilab analyze studies/testing --out results/testing --json

    from analysis.analyze import analyze_study, write_analysis
    a = analyze_study("studies/testing")          # any source of analysis.studysource
    a.document                                     # the `--json` document
    a.figures["metric_bars"].png                   # PNG / SVG bytes of each figure
    write_analysis(a, "results/testing")           # tables, figures, report.html

One function for the command line and the console's Results page: `analyze_source` takes an
open StudySource (a folder, a file, a URL, or a live database session through
`DatabaseSource.from_session`). Statistics follow the paper (Sec. 4.2): trials that count are
averaged per participant and condition; per condition the population mean over participants
with a 95 % t interval; a one-way repeated-measures ANOVA per metric (Greenhouse-Geisser and
Huynh-Feldt epsilons) over the participants who have every condition (the others are named in
a note); Bonferroni-adjusted paired t-tests with Cohen's d_z; the relative change of each
condition's population mean against C1 (or the protocol's first condition, with a note).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from analysis.metrics import (
    METRIC_KEYS,
    METRIC_UNITS,
    PAPER,
    MetricsConfig,
    oscillation_spectrum,
    uniform_contact,
)
from analysis.statistics import (
    CellTable,
    compare_table,
    condition_means,
    relative_change,
    table_from_dict,
)
from analysis.studysource import StudyContext, StudySource, open_source
from analysis.trials import (
    PENDING,
    TRIAL_COLUMNS,
    Column,
    TrialResult,
    arrow_table,
    evaluate_trial,
    excluded,
    mark_superseded,
    trial_table_arrow,
)
from controller import __version__
from controller.errors import InputError

FloatArray = NDArray[np.float64]

PAPER_METRICS: Final = (
    ("mean_f_h_driving_n", "F_h^ave, Driving"),
    ("mean_v_driving_mps", "v_ave, Driving"),
    ("effort_driving_j", "E_h^tot, Driving"),
    ("peak_osc_amplitude_contact_mps", "A_f^max, Contact"),
)
"""The paper's four performance metrics (Fig. perfmetrics), in its order."""

SIGNIFICANCE_P: Final = 0.001
"""The paper's threshold for the null hypothesis (Sec. 4.2), for the significance marks."""

REFERENCE: Final = "C1"
"""The condition effects are relative to (the paper's fixed IOAC)."""

PAPER_EFFECTS: Final = (
    ("effort_driving_j", "C2", -0.20, "Driving effort 20 % lower under the adaptive IOAC (C2)"),
    ("effort_driving_j", "C3", -0.20, "Driving effort 20 % lower under the adaptive FOAC (C3)"),
    ("peak_osc_amplitude_contact_mps", "C3", -0.25, "Contact oscillation 25 % smaller under C3"),
)
"""What the paper reports against C1 (abstract and Sec. 5): (metric, condition, change, text).
It states the directions of F_h (lower) and v (higher) for C2 and C3 without numbers."""

PAPER_DIRECTIONS: Final = (
    ("mean_f_h_driving_n", "C2", -1),
    ("mean_f_h_driving_n", "C3", -1),
    ("mean_v_driving_mps", "C2", +1),
    ("mean_v_driving_mps", "C3", +1),
)

N_PER_PHASE: Final = 100
"""Points per subtask of the time-normalised curves."""
SPECTRUM_GRID_HZ: Final = np.round(np.arange(0.0, 25.0 + 1e-9, 0.05), 10)
"""Common frequency grid the per-trial Contact spectra are interpolated onto, Hz."""
ENERGY_POINTS: Final = 200


@dataclass(frozen=True)
class FigureFiles:
    """One figure as files, with what the report says under it."""

    name: str
    title: str
    caption: str
    png: bytes
    svg: bytes


@dataclass
class StudyAnalysis:
    """Everything `phrilab analyze` writes, in memory (the Results page uses the same)."""

    context: StudyContext
    rows: list[dict[str, Any]]  # the trial table, one row per attempt
    conditions: list[str]  # in protocol order
    reference: str
    document: dict[str, Any]  # the --json document
    participant_means: list[dict[str, Any]]
    condition_summary: list[dict[str, Any]]
    anova: list[dict[str, Any]]
    pairwise: list[dict[str, Any]]
    progress: list[dict[str, Any]]  # per session: slots, valid slots, attempts
    order_balance: dict[str, dict[str, int]]  # slot -> condition -> sessions
    notes: list[str]
    anova_participants: list[str]
    dropped: dict[str, list[str]]  # participant -> conditions lacking a valid trial
    figures: dict[str, FigureFiles] = field(default_factory=dict)
    software_version: str = __version__
    created_utc: str = ""
    config: MetricsConfig = PAPER

    @property
    def excluded(self) -> list[dict[str, Any]]:
        return excluded(self.rows)

    def provenance(self) -> dict[str, Any]:
        """The context the numbers need: source, protocol, order policy, seed, versions,
        notes, who is in the ANOVA, the excluded attempts and why."""
        return {
            "analysis_software_version": self.software_version,
            "created_utc": self.created_utc,
            "study": self.context.to_dict(),
            "reference_condition": self.reference,
            "significance_p": SIGNIFICANCE_P,
            "metrics_config": {
                "band_hz": list(self.config.band_hz),
                "window": self.config.window,
                "min_contact_s": self.config.min_contact_s,
            },
            "anova_participants": self.anova_participants,
            "dropped_from_anova": self.dropped,
            "notes": self.notes,
            "progress": self.progress,
            "order_balance": self.order_balance,
            "excluded": self.excluded,
        }


# ---------------------------------------------------------------------------- statistics


def _finite(x: Any) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


def _cell_table(
    rows: Sequence[dict[str, Any]], key: str, participants: Sequence[str], conditions: Sequence[str]
) -> CellTable | None:
    data: dict[Hashable, dict[Hashable, list[float]]] = {p: {} for p in participants}
    n = 0
    for r in rows:
        if r["valid"] and r.get(key) is not None:
            data.setdefault(r["participant"], {}).setdefault(r["condition"], []).append(r[key])
            n += 1
    if n == 0:
        return None
    return table_from_dict(data, condition_order=conditions)


def _lacking(
    rows: Sequence[dict[str, Any]], participants: Sequence[str], conditions: Sequence[str]
) -> dict[str, list[str]]:
    have = {(r["participant"], r["condition"]) for r in rows if r["valid"]}
    out = {}
    for p in participants:
        missing = [c for c in conditions if (p, c) not in have]
        if missing:
            out[p] = missing
    return out


def _statistics(
    rows: Sequence[dict[str, Any]],
    participants: Sequence[str],
    conditions: Sequence[str],
    reference: str,
) -> tuple[
    dict[str, Any],
    list[dict[str, Any]],
    list[dict[str, Any]],
    list[dict[str, Any]],
    list[dict[str, Any]],
    list[str],
]:
    """The --json document and the summary tables, for every metric key."""
    doc_conditions: dict[str, Any] = {}
    excluded_rows = excluded(rows)
    for c in conditions:
        valid = [r for r in rows if r["valid"] and r["condition"] == c]
        doc_conditions[c] = {
            "n_participants": len({r["participant"] for r in valid}),
            "n_trials": len(valid),
            "excluded": [
                {k: e[k] for k in ("participant", "session", "slot", "attempt", "reason")}
                for e in excluded_rows
                if e["condition"] == c
            ],
        }
    anova: dict[str, Any] = {}
    pairwise: dict[str, Any] = {}
    effects: dict[str, Any] = {}
    means_rows: dict[tuple[str, str], dict[str, Any]] = {}
    summary_rows: list[dict[str, Any]] = []
    anova_rows: list[dict[str, Any]] = []
    pair_rows: list[dict[str, Any]] = []
    complete: list[str] = []
    for key in METRIC_KEYS:
        table = _cell_table(rows, key, participants, conditions)
        summary = condition_means(table) if table is not None else {}
        for j, c in enumerate(conditions):
            ci = summary.get(c)
            col = table.means[table.counts[:, j] > 0, j] if table is not None else np.zeros(0)
            mean = ci.mean if ci is not None else (float(col.mean()) if col.size else None)
            doc_conditions[c][key] = {
                "mean": _finite(mean),
                "ci_low": None if ci is None else _finite(ci.ci_low),
                "ci_high": None if ci is None else _finite(ci.ci_high),
            }
            summary_rows.append(
                {
                    "condition": c,
                    "metric": key,
                    "unit": METRIC_UNITS.get(key, ""),
                    "n_participants": int(col.size),
                    "mean": _finite(mean),
                    "sd": None if ci is None else _finite(ci.sd),
                    "ci_low": None if ci is None else _finite(ci.ci_low),
                    "ci_high": None if ci is None else _finite(ci.ci_high),
                }
            )
        if table is not None:
            for i, who in enumerate(table.participants):
                for j, cond in enumerate(table.conditions):
                    if table.counts[i, j]:
                        cell = means_rows.setdefault(
                            (str(who), str(cond)),
                            {
                                "participant": who,
                                "condition": cond,
                                "n_trials": int(table.counts[i, j]),
                            },
                        )
                        cell[key] = float(table.means[i, j])
        ref_mean = doc_conditions[reference][key]["mean"] if reference in doc_conditions else None
        effects[key] = {
            c: (
                None
                if ref_mean is None or doc_conditions[c][key]["mean"] is None
                else relative_change(doc_conditions[c][key]["mean"], ref_mean)
            )
            for c in conditions
        }
        for row in summary_rows[-len(conditions) :]:
            row["relative_change_vs_reference"] = effects[key][row["condition"]]
        anova[key] = None
        pairwise[key] = []
        if table is None or len(conditions) < 2:
            continue
        try:
            comparison = compare_table(table, missing="drop")
        except InputError:
            continue  # fewer than 2 complete participants: said in the notes
        complete = [str(p) for p in comparison.table.participants]
        a = comparison.anova
        anova[key] = {
            "f": _finite(a.f),
            "df1": a.df1,
            "df2": a.df2,
            "p": _finite(a.p),
            "p_gg": _finite(a.p_gg),
            "eps_gg": _finite(a.epsilon_gg),
            "eps_hf": _finite(a.epsilon_hf),
        }
        anova_rows.append(
            {
                "metric": key,
                "n_participants": a.n_subjects,
                "f": _finite(a.f),
                "df1": a.df1,
                "df2": a.df2,
                "p": _finite(a.p),
                "eps_gg": _finite(a.epsilon_gg),
                "p_gg": _finite(a.p_gg),
                "eps_hf": _finite(a.epsilon_hf),
                "p_hf": _finite(a.p_hf),
                "partial_eta_squared": _finite(a.partial_eta_squared),
            }
        )
        for t in comparison.pairwise:
            pairwise[key].append(
                {
                    "a": t.condition_a,
                    "b": t.condition_b,
                    "t": _finite(t.t),
                    "p_bonferroni": _finite(t.p_bonferroni),
                    "dz": _finite(t.dz),
                }
            )
            pair_rows.append(
                {
                    "metric": key,
                    "a": t.condition_a,
                    "b": t.condition_b,
                    "n_participants": t.df + 1,
                    "mean_difference": _finite(t.mean_difference),
                    "t": _finite(t.t),
                    "df": t.df,
                    "p": _finite(t.p),
                    "p_bonferroni": _finite(t.p_bonferroni),
                    "dz": _finite(t.dz),
                    "significant": t.p_bonferroni < SIGNIFICANCE_P,
                }
            )
    document = {
        "conditions": doc_conditions,
        "anova": anova,
        "pairwise": pairwise,
        "effects": effects,
    }
    order = {p: i for i, p in enumerate(participants)}
    cidx = {c: i for i, c in enumerate(conditions)}
    means = sorted(
        means_rows.values(),
        key=lambda r: (order.get(r["participant"], 1 << 30), cidx[r["condition"]]),
    )
    return document, means, summary_rows, anova_rows, pair_rows, complete


# ---------------------------------------------------------------------------- figure data


def _resample(x: FloatArray, start: int, stop: int, n: int) -> FloatArray:
    """x[start:stop] linearly interpolated onto n points spanning it (NaN if < 2 samples)."""
    if stop - start < 2:
        return np.full(n, np.nan)
    seg = np.asarray(x[start:stop], dtype=np.float64)
    return np.interp(np.linspace(0.0, 1.0, n), np.linspace(0.0, 1.0, seg.size), seg)


def mean_ci_curve(
    a: FloatArray, confidence: float = 0.95
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Pointwise mean over rows of a (rows, points) and its t interval (NaN rows skipped;
    the interval collapses onto the mean where fewer than 2 rows have a value)."""
    a = np.asarray(a, dtype=np.float64)
    n = np.isfinite(a).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nansum(a, axis=0) / np.where(n > 0, n, 1)
        mean = np.where(n > 0, mean, np.nan)
        dev = np.where(np.isfinite(a), a - mean, 0.0)
        sd = np.sqrt((dev**2).sum(axis=0) / np.where(n > 1, n - 1, 1))
        q = stats.t.ppf(0.5 + confidence / 2.0, np.maximum(n - 1, 1))
        half = np.where(n > 1, q * sd / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, mean - half, mean + half


class _FigureData:
    """Per-trial ingredients of the figures, gathered while the trials stream past."""

    def __init__(self, config: MetricsConfig) -> None:
        self.config = config
        self.curves: dict[str, dict[str, dict[str, list[FloatArray]]]] = {"v_mps": {}, "f_h_n": {}}
        self.spectra: dict[str, dict[str, list[FloatArray]]] = {}
        self.energy: dict[str, list[FloatArray]] = {}
        self.sample: TrialResult | None = None

    def add(self, r: TrialResult) -> None:
        rec, sig, seg = r.records, r.signals, r.segments
        if rec is None or sig is None or seg is None:
            return
        p, c = str(r.row["participant"]), str(r.row["condition"])
        bounds = ((r.arm_index, seg.driving_start), (seg.driving_start, seg.contact_start),
                  (seg.contact_start, seg.contact_stop))  # fmt: skip
        for name, x in (("v_mps", sig.v_mps), ("f_h_n", sig.f_h_n)):
            curve = np.concatenate([_resample(x, a, b, N_PER_PHASE) for a, b in bounds])
            self.curves[name].setdefault(c, {}).setdefault(p, []).append(curve)
        v, fs = uniform_contact(sig.t_s, sig.v_mps, seg)
        f_hz, amp = oscillation_spectrum(v, fs, self.config)
        spectrum = np.interp(SPECTRUM_GRID_HZ, f_hz, amp)
        self.spectra.setdefault(c, {}).setdefault(p, []).append(spectrum)
        energy = rec["energy_j"].astype(np.float64)
        self.energy.setdefault(c, []).append(
            _resample(energy, r.arm_index, len(rec), ENERGY_POINTS)
        )

    @staticmethod
    def _over_participants(
        by: Mapping[str, Sequence[FloatArray]],
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        per_participant = np.array([np.nanmean(np.array(v), axis=0) for v in by.values()])
        return mean_ci_curve(per_participant)


def _pick_sample(results: Sequence[TrialResult]) -> TrialResult | None:
    """The paper's sample plot shows an adaptive IOAC (C2) trial: the first valid C2 trial,
    else the first valid trial."""
    valid = [r for r in results if r.valid and r.records is not None]
    for r in valid:
        if r.row["condition"] == "C2":
            return r
    return valid[0] if valid else None


def _stability_inputs(
    context: StudyContext,
) -> tuple[Any, list[tuple[str, float, float, float]], str]:
    from analysis.stability import ContactLoop
    from controller.conditions import parse_condition

    points = []
    for snap in context.conditions:
        cond = parse_condition(snap, where=f"protocol condition {snap.get('name')!r}")
        m, b, alpha = cond.in_contact
        points.append((cond.name, float(m), float(b), float(alpha)))
    material = context.material
    if material:
        from analysis.calibration import plant_contact_loop
        from controller.sim.material import Material

        loop = plant_contact_loop(Material(**material), m=50.0, alpha=1.0)
        return loop, points, f"\nsimulated plant: {material.get('name')}, nominal arm"
    return ContactLoop(m_kg=50.0, alpha=1.0), points, "\nloop: phrilab stability defaults"


def _figures(data: _FigureData, a: StudyAnalysis, doc: dict[str, Any]) -> dict[str, FigureFiles]:
    from analysis import figures as fig

    out: dict[str, FigureFiles] = {}

    def add(name: str, title: str, caption: str, figure: Any) -> None:
        png, svg = fig.render(figure)
        out[name] = FigureFiles(name, title, caption, png, svg)

    conds = a.conditions
    if data.sample is not None:
        row = data.sample.row
        add(
            "sample_trial",
            "Sample trial",
            "Velocity, human and interaction force (a); the classifier's raw and processed "
            "labels and the admittance damping b (b). Dotted lines: Driving and Contact onsets "
            "and the target depth (paper Figs. sampletimeplot, sampleseries2).",
            fig.sample_trial_figure(
                data.sample,
                f"{row['participant']}, slot {row['slot']}, {row['condition']} "
                f"(segments: {row['segment_source']})",
            ),
        )
    curves = {
        name: {c: data._over_participants(by[c]) for c in conds if c in by}
        for name, by in data.curves.items()
    }
    if any(curves.values()):
        add(
            "time_normalised",
            "Time-normalised curves",
            "Velocity and human force with each subtask's time normalised to 0..1, per "
            "condition the mean over participants (each participant's mean over trials) and "
            "its 95 % confidence interval (paper Fig. shadedtimeplots).",
            fig.time_normalised_figure(curves, N_PER_PHASE),
        )
    ref = a.reference
    bars: dict[str, dict[str, tuple[float, float, float] | None]] = {}
    significant: dict[str, list[tuple[str, str]]] = {}
    for key, _ in PAPER_METRICS:
        ref_mean = doc["conditions"].get(ref, {}).get(key, {}).get("mean")
        bars[key] = {}
        for c in conds:
            s = doc["conditions"][c][key]
            if ref_mean in (None, 0.0) or s["mean"] is None:
                bars[key][c] = None
                continue
            lo = s["ci_low"] if s["ci_low"] is not None else s["mean"]
            hi = s["ci_high"] if s["ci_high"] is not None else s["mean"]
            bars[key][c] = (s["mean"] / ref_mean, lo / ref_mean, hi / ref_mean)
        significant[key] = [
            (p["a"], p["b"])
            for p in doc["pairwise"][key]
            if p["p_bonferroni"] is not None and p["p_bonferroni"] < SIGNIFICANCE_P
        ]
    if any(v is not None for b in bars.values() for v in b.values()):
        add(
            "metric_bars",
            "Performance metrics",
            f"Per condition the population mean of the participants' means, normalised by "
            f"{ref}'s, with its 95 % confidence interval; * marks pairs whose "
            f"Bonferroni-adjusted paired t-test has p < {SIGNIFICANCE_P:g} "
            "(paper Fig. perfmetrics).",
            fig.metric_bars_figure(
                list(PAPER_METRICS),  # bars are ratios: no unit in the titles
                conds,
                bars,
                significant,
                ref,
                SIGNIFICANCE_P,
            ),
        )
    spectra = {c: data._over_participants(data.spectra[c]) for c in conds if c in data.spectra}
    if spectra:
        add(
            "spectra",
            "Contact velocity spectra",
            "Single-sided amplitude spectrum of the band-passed Contact velocity, the one "
            "A_f^max is the peak of; per condition the mean over participants and its 95 % "
            "confidence interval.",
            fig.spectra_figure(SPECTRUM_GRID_HZ, spectra, a.config.band_hz, a.config.window),
        )
    energy = {c: np.array(data.energy[c]) for c in conds if c in data.energy}
    if energy:
        add(
            "passivity",
            "Exchanged energy",
            "Energy into the controller port (the passivity observer, reset at arm) over each "
            "trial's normalised time: every trial (a), per condition its range and mean (b). "
            "Below zero the system would have generated energy (paper Fig. passivity).",
            fig.passivity_figure(np.linspace(0.0, 1.0, ENERGY_POINTS), energy),
        )
    try:
        loop, points, description = _stability_inputs(a.context)
    except InputError as exc:
        a.notes.append(f"no stability map: {exc}")
    else:
        add(
            "stability_map",
            "Stability map",
            "Contact-phase stability of the closed loop over admittance damping b and mass m, "
            "for IOAC and for each fractional order the conditions use at Contact; the "
            "markers are the conditions' Contact settings (paper Fig. stabilitymap).",
            fig.stability_figure(loop, points, description=description),
        )
    return out


# ---------------------------------------------------------------------------- the analysis


def _progress(
    context: StudyContext, rows: Sequence[dict[str, Any]]
) -> tuple[list[dict[str, Any]], dict[str, dict[str, int]]]:
    progress = []
    balance: dict[str, dict[str, int]] = {}
    for s in context.sessions:
        mine = [r for r in rows if r["session"] == s["session"]]
        order = s.get("order") or []
        progress.append(
            {
                "session": s["session"],
                "participant": s["participant"],
                "status": s.get("status"),
                "slots": len(order),
                "valid_slots": len({r["slot"] for r in mine if r["valid"]}),
                "attempts": len(mine),
            }
        )
        for slot, cond in enumerate(order, start=1):
            balance.setdefault(str(slot), {}).setdefault(cond, 0)
            balance[str(slot)][cond] += 1
    return progress, balance


def analyze_source(
    source: StudySource,
    *,
    figures: bool = True,
    progress: Callable[[int, int], None] | None = None,
    config: MetricsConfig = PAPER,
) -> StudyAnalysis:
    """Analyse an open StudySource (see the module docstring); progress(done, total) per
    trial. Raises InputError for a study the analysis cannot read."""
    context = source.context
    conditions = list(context.condition_names)
    total = source.n_trials
    results: list[TrialResult] = []
    for i, loaded in enumerate(source.trials(), start=1):
        results.append(evaluate_trial(loaded.meta, loaded.records, loaded.onsets, config))
        if progress is not None:
            progress(i, total)
    mark_superseded(results)
    notes = list(context.notes)
    data = _FigureData(config)
    sample = _pick_sample(results)
    for r in results:
        if r.valid:
            data.add(r)
        if r is not sample:  # only the sample trial's records are kept (memory)
            r.records = r.signals = None
    data.sample = sample
    rows = [r.row for r in results]
    extra = sorted({r["condition"] for r in rows} - set(conditions))
    if extra:
        notes.append(f"trials of conditions not in the protocol: {', '.join(extra)} (appended)")
        conditions += extra
    if REFERENCE in conditions:
        reference = REFERENCE
    elif conditions:
        reference = conditions[0]
        notes.append(
            f"no condition {REFERENCE}: effects are relative to the protocol's first "
            f"condition, {reference}"
        )
    else:
        raise InputError("the protocol has no conditions")
    participants = list(
        dict.fromkeys(
            [s["participant"] for s in context.sessions] + [r["participant"] for r in rows]
        )
    )
    document, means, summary, anova_rows, pair_rows, complete = _statistics(
        rows, participants, conditions, reference
    )
    lacking = _lacking(rows, participants, conditions)
    if lacking:
        named = "; ".join(f"{p} (no valid trial in {', '.join(c)})" for p, c in lacking.items())
        notes.append(f"dropped from the ANOVA and pairwise tests: {named}")
    if len(complete) < 2:
        have_all = [p for p in participants if p not in lacking]  # also a lone one: no ANOVA
        notes.append(
            f"no ANOVA: {len(have_all)} participant(s) have a valid trial in every condition "
            "(2 needed)"
        )
    n_excluded = len(excluded(rows))
    if n_excluded:
        notes.append(f"{n_excluded} of {len(rows)} attempts excluded (reasons in the table)")
    n_pending = sum(r["status"] == PENDING for r in rows)
    if n_pending:
        notes.append(f"{n_pending} attempts not run yet (pending): the study is in progress")
    prog, balance = _progress(context, rows)
    analysis = StudyAnalysis(
        context=context,
        rows=rows,
        conditions=conditions,
        reference=reference,
        document=document,
        participant_means=means,
        condition_summary=summary,
        anova=anova_rows,
        pairwise=pair_rows,
        progress=prog,
        order_balance=balance,
        notes=notes,
        anova_participants=complete,
        dropped=lacking,
        created_utc=datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%SZ"),
        config=config,
    )
    if figures:
        analysis.figures = _figures(data, analysis, document)
    return analysis


def analyze_study(
    source: str | Path,
    *,
    protocol: int | str | None = None,
    figures: bool = True,
    progress: Callable[[int, int], None] | None = None,
    config: MetricsConfig = PAPER,
) -> StudyAnalysis:
    """analyze_source on the study at `source` (analysis.studysource.open_source)."""
    with open_source(source, protocol) as src:
        return analyze_source(src, figures=figures, progress=progress, config=config)


# ---------------------------------------------------------------------------- files

PARTICIPANT_MEANS_COLUMNS: Final = (
    Column("participant", "text", "", "participant code"),
    Column("condition", "text", "", "condition"),
    Column("n_trials", "int", "", "valid trials averaged"),
    *(
        Column(c.name, "float", c.unit, f"mean over the participant's valid trials: {c.meaning}")
        for c in TRIAL_COLUMNS
        if c.name in METRIC_KEYS
    ),
)
CONDITION_SUMMARY_COLUMNS: Final = (
    Column("condition", "text", "", "condition"),
    Column("metric", "text", "", "metric key (trials table)"),
    Column("unit", "text", "", "unit of mean, sd, ci_low, ci_high"),
    Column("n_participants", "int", "", "participants with a valid trial in the condition"),
    Column("mean", "float", "metric", "population mean of the participants' means"),
    Column("sd", "float", "metric", "standard deviation of the participants' means (n - 1)"),
    Column("ci_low", "float", "metric", "95 % t confidence interval, lower end"),
    Column("ci_high", "float", "metric", "95 % t confidence interval, upper end"),
    Column(
        "relative_change_vs_reference",
        "float",
        "1",
        "(mean - reference mean) / reference mean; the reference is C1, else the first condition",
    ),
)
ANOVA_COLUMNS: Final = (
    Column("metric", "text", "", "metric key"),
    Column("n_participants", "int", "", "participants with every condition (the others dropped)"),
    Column("f", "float", "1", "F = MS_conditions / MS_error"),
    Column("df1", "float", "", "k - 1"),
    Column("df2", "float", "", "(n - 1)(k - 1)"),
    Column("p", "float", "1", "p, sphericity assumed"),
    Column("eps_gg", "float", "1", "Greenhouse-Geisser epsilon"),
    Column("p_gg", "float", "1", "p with both dfs scaled by eps_gg"),
    Column("eps_hf", "float", "1", "Huynh-Feldt epsilon (capped at 1)"),
    Column("p_hf", "float", "1", "p with both dfs scaled by eps_hf"),
    Column("partial_eta_squared", "float", "1", "SS_conditions / (SS_conditions + SS_error)"),
)
PAIRWISE_COLUMNS: Final = (
    Column("metric", "text", "", "metric key"),
    Column("a", "text", "", "first condition"),
    Column("b", "text", "", "second condition"),
    Column("n_participants", "int", "", "participants with every condition"),
    Column("mean_difference", "float", "metric", "mean over participants of (a - b)"),
    Column("t", "float", "1", "paired t statistic"),
    Column("df", "int", "", "n - 1"),
    Column("p", "float", "1", "two-sided p, unadjusted"),
    Column("p_bonferroni", "float", "1", "p times the number of pairs, capped at 1"),
    Column("dz", "float", "1", "Cohen's d_z = mean(a - b) / sd(a - b)"),
    Column("significant", "bool", "", f"p_bonferroni < {SIGNIFICANCE_P:g} (the paper's threshold)"),
)
OUTPUT_TABLES: Final = {
    "trials": TRIAL_COLUMNS,
    "participant_means": PARTICIPANT_MEANS_COLUMNS,
    "condition_summary": CONDITION_SUMMARY_COLUMNS,
    "anova": ANOVA_COLUMNS,
    "pairwise": PAIRWISE_COLUMNS,
}
"""The tables `write_analysis` writes (name.csv), with their columns."""


def dictionary_rows(tables: Mapping[str, Sequence[Column]]) -> list[dict[str, str]]:
    """(table, column, unit, meaning) rows of a data dictionary."""
    return [
        {"table": t, "column": c.name, "unit": c.unit, "meaning": c.meaning}
        for t, cols in tables.items()
        for c in cols
    ]


def write_analysis(analysis: StudyAnalysis, out: str | Path) -> list[Path]:
    """Write every output into the folder `out` (new, or empty; never overwritten): the
    tables as CSV (trials also as Parquet), dictionary.csv, analysis.json (the --json
    document), provenance.json, figures/NAME.png and .svg, report.html. Built in a hidden
    sibling folder and renamed into place, so a failure leaves nothing."""
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    from analysis.report import report_html

    dest = Path(out).expanduser()
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise InputError(f"output folder {dest} exists and is not empty (never overwritten)")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
        tables = {
            "trials": analysis.rows,
            "participant_means": analysis.participant_means,
            "condition_summary": analysis.condition_summary,
            "anova": analysis.anova,
            "pairwise": analysis.pairwise,
        }
        for name, rows in tables.items():
            table = arrow_table(rows, OUTPUT_TABLES[name])
            pcsv.write_csv(table, tmp / f"{name}.csv")
        pq.write_table(trial_table_arrow(analysis.rows), tmp / "trials.parquet")
        pcsv.write_csv(
            arrow_table(dictionary_rows(OUTPUT_TABLES), DICTIONARY_COLUMNS), tmp / "dictionary.csv"
        )
        (tmp / "analysis.json").write_text(
            json.dumps(analysis.document, indent=1, allow_nan=False) + "\n"
        )
        (tmp / "provenance.json").write_text(
            json.dumps(analysis.provenance(), indent=1, default=str) + "\n"
        )
        (tmp / "figures").mkdir()
        for f in analysis.figures.values():
            (tmp / "figures" / f"{f.name}.png").write_bytes(f.png)
            (tmp / "figures" / f"{f.name}.svg").write_bytes(f.svg)
        (tmp / "report.html").write_text(report_html(analysis), encoding="utf-8")
        if dest.exists():
            dest.rmdir()
        tmp.rename(dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return sorted(p for p in dest.rglob("*") if p.is_file())


DICTIONARY_COLUMNS: Final = (
    Column("table", "text", "", "table (file name without suffix)"),
    Column("column", "text", "", "column name"),
    Column("unit", "text", "", "unit (SI; 1: dimensionless; metric: that of the metric)"),
    Column("meaning", "text", "", "what the column holds"),
)


__all__ = [
    "OUTPUT_TABLES",
    "PAPER_EFFECTS",
    "PAPER_METRICS",
    "SIGNIFICANCE_P",
    "FigureFiles",
    "StudyAnalysis",
    "analyze_source",
    "analyze_study",
    "dictionary_rows",
    "mean_ci_curve",
    "write_analysis",
]
