"""The paper's study figures, drawn with matplotlib's Agg canvas (no GUI, no pyplot state).

    from analysis.figures import render
    png, svg = render(sample_trial_figure(result, condition))

Each `*_figure` function returns a matplotlib Figure; `render` gives its PNG and SVG bytes.
The data they take are built by analysis.analyze (time-normalised curves, spectra, energies
per trial, and the statistics); docs/analysis.md describes every figure.
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Mapping, Sequence
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from analysis.trials import TrialResult, t_since_arm
from controller import subtask

FloatArray = NDArray[np.float64]

COLOURS: Final = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2")
PHASES: Final = ("Idle", "Driving", "Contact")


def _figure(width: float, height: float, rows: int = 1, cols: int = 1, **kw: Any) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def render(fig: Any, dpi: int = 110) -> tuple[bytes, bytes]:
    """The figure as PNG and SVG bytes (no dates in the files, so reruns give the same SVG)."""
    png, svg = io.BytesIO(), io.BytesIO()
    fig.savefig(png, format="png", dpi=dpi, metadata={"Software": None})
    fig.set_layout_engine("none")  # the PNG's layout stands: laying out again costs seconds
    import matplotlib

    with matplotlib.rc_context({"svg.hashsalt": "phrilab", "svg.fonttype": "none"}):
        fig.savefig(svg, format="svg", metadata={"Date": None, "Creator": None})
    return png.getvalue(), svg.getvalue()


def colour(i: int) -> str:
    return COLOURS[i % len(COLOURS)]


def _onset_lines(ax: Any, times: Sequence[float | None]) -> None:
    for t in times:
        if t is not None and np.isfinite(t):
            ax.axvline(t, color="0.4", lw=0.8, ls=":")


def sample_trial_figure(result: TrialResult, title: str) -> Any:
    """Fig. sampletimeplot / sampleseries2: v, F_h and F_int of one trial (a); the raw and
    processed labels and the damping b(t) (b); dotted lines at t_d, t_c and the target."""
    rec = result.records
    assert rec is not None
    t = t_since_arm(rec)
    row = result.row
    fig, axes = _figure(9.0, 6.0, 2, 1, sharex=True)
    ax, axl = axes[0, 0], axes[1, 0]
    ax.plot(t, rec["v_mps"] * 1000.0, color=colour(0), lw=1.0, label="v")
    ax.set_ylabel("v [mm/s]", color=colour(0))
    axf = ax.twinx()
    axf.plot(t, rec["f_h_n"], color=colour(1), lw=1.0, label="F_h")
    axf.plot(t, rec["f_int_n"], color=colour(2), lw=1.0, label="F_int")
    axf.set_ylabel("force [N]")
    lines = ax.get_lines() + axf.get_lines()
    ax.legend(lines, [str(line.get_label()) for line in lines], loc="upper left", fontsize=8)
    ax.set_title(f"(a) {title}", loc="left", fontsize=10)
    axl.step(t, rec["raw_label"], where="post", color="#1f4e9c", lw=1.2, label="raw label")
    axl.step(t, rec["label"], where="post", color="#d62728", lw=1.2, ls="-.", label="processed")
    if (rec["truth"] >= 0).any():
        axl.step(t, rec["truth"], where="post", color="0.6", lw=0.8, label="truth")
    axl.set_yticks([subtask.IDLE, subtask.DRIVING, subtask.CONTACT], ["Idle", "Driving", "Contact"])
    axl.set_ylim(-0.6, 2.6)
    axl.set_xlabel("time since arm [s]")
    axb = axl.twinx()
    axb.plot(t, rec["b_nspm"], "k--", lw=1.0, label="b")
    axb.set_ylabel("b [N s/m]")
    lines = axl.get_lines() + axb.get_lines()
    axl.legend(lines, [str(line.get_label()) for line in lines], loc="upper left", fontsize=8)
    axl.set_title("(b) subtask labels and admittance damping", loc="left", fontsize=10)
    for a in (ax, axl):
        _onset_lines(a, [row.get("t_driving_s"), row.get("t_contact_s"), row.get("t_target_s")])
    return fig


def _band(
    ax: Any, x: FloatArray, stats: tuple[FloatArray, FloatArray, FloatArray], c: str, label: str
) -> None:
    mean, lo, hi = stats
    ax.plot(x, mean, color=c, lw=1.4, label=label)
    ax.fill_between(x, lo, hi, color=c, alpha=0.2, lw=0)


def time_normalised_figure(
    curves: Mapping[str, Mapping[str, tuple[FloatArray, FloatArray, FloatArray]]],
    n_per_phase: int,
) -> Any:
    """Fig. shadedtimeplots: v and F_h over time normalised per subtask (Idle, Driving,
    Contact each 0..1), per condition the mean over participants and its 95 % CI.

    curves: {signal ("v_mps", "f_h_n"): {condition: (mean, ci_low, ci_high)}}, each of shape
    (3 n_per_phase,).
    """
    fig, axes = _figure(9.0, 5.5, 2, 1, sharex=True)
    x = np.concatenate([i + np.linspace(0.0, 1.0, n_per_phase) for i in range(3)])
    for ax, (signal, label, scale) in zip(
        axes[:, 0], (("v_mps", "v [mm/s]", 1000.0), ("f_h_n", "F_h [N]", 1.0)), strict=True
    ):
        for i, (cond, stats) in enumerate(curves.get(signal, {}).items()):
            _band(ax, x, tuple(s * scale for s in stats), colour(i), cond)  # type: ignore[arg-type]
        for b in (1.0, 2.0):
            ax.axvline(b, color="0.5", lw=0.8)
        ax.set_ylabel(label)
        ax.legend(fontsize=8, loc="upper left")
    axes[1, 0].set_xticks([0.5, 1.5, 2.5], list(PHASES))
    axes[1, 0].set_xlabel("time normalised within each subtask")
    axes[0, 0].set_title(
        "Mean over participants, shaded: 95 % confidence interval", loc="left", fontsize=10
    )
    return fig


def metric_bars_figure(
    metrics: Sequence[tuple[str, str]],
    conditions: Sequence[str],
    bars: Mapping[str, Mapping[str, tuple[float, float, float] | None]],
    significant: Mapping[str, Sequence[tuple[str, str]]],
    reference: str,
    threshold: float,
) -> Any:
    """Fig. perfmetrics: per metric, each condition's population mean normalised by the
    reference condition's (bars) with the 95 % CI (error lines); brackets with an asterisk
    mark pairs whose Bonferroni-adjusted paired t-test has p < threshold.

    bars: {metric: {condition: (mean, ci_low, ci_high) / reference mean, or None}}.
    """
    fig, axes = _figure(3.0 * len(metrics), 3.8, 1, len(metrics))
    for ax, (key, title) in zip(axes[0], metrics, strict=True):
        x = np.arange(len(conditions))
        top = 0.0
        for i, c in enumerate(conditions):
            v = bars.get(key, {}).get(c)
            if v is None:
                continue
            mean, lo, hi = v
            ax.bar(i, mean, color=colour(i), alpha=0.8)
            ax.errorbar(i, mean, yerr=[[mean - lo], [hi - mean]], color="k", capsize=4, lw=1)
            top = max(top, hi)
        step = 0.08 * max(top, 1e-9)
        level = top + step
        index = {c: i for i, c in enumerate(conditions)}
        for a, b in significant.get(key, ()):
            i, j = index[a], index[b]
            ax.plot([i, i, j, j], [level - step / 3, level, level, level - step / 3], "k-", lw=1)
            ax.text((i + j) / 2, level, "*", ha="center", va="bottom", fontsize=12)
            level += step
        ax.set_ylim(0.0, max(level + step, 1e-9))
        ax.set_xticks(x, list(conditions))
        ax.set_title(title, fontsize=10)
        ax.axhline(1.0, color="0.6", lw=0.8, ls="--")
    axes[0, 0].set_ylabel(f"normalised to {reference} (= 1)")
    fig.suptitle(
        f"Mean ± 95 % CI over participants; * Bonferroni-adjusted paired t-test p < {threshold:g}",
        fontsize=10,
    )
    return fig


def spectra_figure(
    f_hz: FloatArray,
    spectra: Mapping[str, tuple[FloatArray, FloatArray, FloatArray]],
    band_hz: tuple[float, float],
    window: str,
) -> Any:
    """The single-sided amplitude spectra of the band-passed Contact velocity (what the
    A_f^max metric takes the peak of): per condition the mean over participants, 95 % CI."""
    fig, axes = _figure(8.0, 4.0)
    ax = axes[0, 0]
    for i, (cond, (mean, lo, hi)) in enumerate(spectra.items()):
        # An amplitude is never negative: the interval's lower end is drawn from 0.
        _band(ax, f_hz, (mean * 1000.0, np.maximum(lo, 0.0) * 1000.0, hi * 1000.0), colour(i), cond)
    ax.axvspan(band_hz[0], band_hz[1], color="0.93", zorder=0)
    ax.set_xlim(0.0, band_hz[1] * 1.25)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("amplitude of v [mm/s]")
    ax.set_title(
        f"Contact velocity spectrum ({band_hz[0]:g}-{band_hz[1]:g} Hz band-pass, {window} window)",
        loc="left",
        fontsize=10,
    )
    ax.legend(fontsize=8)
    return fig


def passivity_figure(x: FloatArray, energy: Mapping[str, FloatArray]) -> Any:
    """Fig. passivity: the energy into the controller port (passivity observer, J) over the
    trial's normalised time, (a) every trial, (b) per condition its range and mean.
    A passive (non-generating) system keeps it at or above zero.

    energy: {condition: array of shape (trials, len(x))}.
    """
    fig, axes = _figure(9.0, 5.5, 2, 1, sharex=True)
    a, b = axes[0, 0], axes[1, 0]
    for i, (cond, e) in enumerate(energy.items()):
        for j, trial in enumerate(e):
            a.plot(x, trial, color=colour(i), lw=0.6, alpha=0.5, label=cond if j == 0 else None)
        if len(e):
            b.fill_between(x, e.min(axis=0), e.max(axis=0), color=colour(i), alpha=0.2, lw=0)
            b.plot(x, e.mean(axis=0), color=colour(i), lw=1.4, label=cond)
    for ax, title in ((a, "(a) every trial"), (b, "(b) range (shaded) and mean")):
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_ylabel("exchanged energy [J]")
        ax.set_title(title, loc="left", fontsize=10)
        ax.legend(fontsize=8, loc="upper left")
    b.set_xlabel("time normalised over the trial (arm to end)")
    return fig


def stability_figure(
    loop: Any,
    conditions: Sequence[tuple[str, float, float, float]],
    b_range: tuple[float, float] = (0.0, 800.0),
    m_range: tuple[float, float] = (5.0, 100.0),
    description: str = "",
) -> Any:
    """Fig. stabilitymap for the conditions used: one panel per Contact fractional order
    among them (IOAC alpha = 1 always shown), stable (b, m) cells coloured, b* drawn, and each
    condition's Contact setting marked. conditions: (name, m, b, alpha) at Contact."""
    from matplotlib.colors import ListedColormap

    from analysis.stability import critical_damping_curve, stability_map

    alphas = sorted({1.0} | {a for _, _, _, a in conditions}, reverse=True)
    fig, axes = _figure(4.6 * len(alphas), 4.2, 1, len(alphas), sharey=True)
    b = np.linspace(b_range[0], b_range[1], 81)
    m = np.linspace(m_range[0], m_range[1], 39)
    for ax, alpha, col in zip(axes[0], alphas, ("#4c8bd6", "#e08a3c", "#62b36b"), strict=False):
        case = dataclasses.replace(loop, alpha=alpha)
        stable = stability_map(case, b, m)
        ax.pcolormesh(
            b, m, stable.astype(float), shading="nearest",
            cmap=ListedColormap(["white", col]), vmin=0.0, vmax=1.0, rasterized=True,
        )  # fmt: skip
        ax.plot(critical_damping_curve(case, m, b_range), m, "k-", lw=1.4, label="b*")
        for i, (name, mc, bc, ac) in enumerate(conditions):
            if ac == alpha:  # shrinking markers: conditions sharing a setting stay visible
                size = max(4.0, 11.0 - 2.5 * i)
                ax.plot([bc], [mc], "o", color=colour(i), mec="k", ms=size, label=f"{name} contact")
        ax.set_title(("IOAC" if alpha == 1.0 else "FOAC") + f" (alpha = {alpha:.2f})", fontsize=10)
        ax.set_xlabel("b [N s/m]")
        ax.legend(fontsize=8, loc="lower right")
    axes[0, 0].set_ylabel("m [kg]")
    fig.suptitle(f"Contact-phase stability map (coloured: stable){description}", fontsize=10)
    return fig


def draw_effects_figure(
    metrics: Sequence[tuple[str, str]],
    per_draw: Mapping[str, Mapping[str, Sequence[float | None]]],
    reference: str,
) -> Any:
    """The condition effects over independent study draws: per metric (a panel) and condition,
    every draw's relative change of the population mean against the reference (dots), the
    median (bar) and the 2.5-97.5 % interval over draws (line); the axis is linear within
    +-100 % and logarithmic beyond.

    per_draw: {metric: {condition: [change per draw, None where it has none]}}.
    """
    fig, axes = _figure(3.0 * len(metrics), 3.8, 1, len(metrics), sharey=True)
    rng = np.random.default_rng(0)  # a fixed horizontal jitter: reruns give the same SVG
    for ax, (key, title) in zip(axes[0], metrics, strict=True):
        conds = [c for c in per_draw.get(key, {}) if c != reference]
        for i, c in enumerate(conds):
            v = np.array([x for x in per_draw[key][c] if x is not None], dtype=np.float64) * 100
            if v.size == 0:
                continue
            jitter = rng.uniform(-0.12, 0.12, v.size)
            ax.plot(i + jitter, v, "o", ms=3.5, color=colour(i), alpha=0.7)
            lo, mid, hi = np.percentile(v, [2.5, 50.0, 97.5])
            ax.plot([i - 0.25, i + 0.25], [mid, mid], color="k", lw=1.5)
            ax.plot([i + 0.3, i + 0.3], [lo, hi], color="k", lw=1)
        ax.axhline(0.0, color="0.6", lw=0.8, ls="--")
        # Linear within +-100 %, compressed above: a control that rings x10 stays on the page.
        ax.set_yscale("symlog", linthresh=100.0, linscale=2.0)
        ticks = [-100, -50, -25, 0, 25, 50, 100, 300, 1000, 3000]
        ax.set_yticks(ticks, [f"{t:+d}" if t else "0" for t in ticks])
        ax.grid(axis="y", color="0.9", lw=0.6)
        ax.set_xticks(np.arange(len(conds)), conds)
        ax.set_xlim(-0.6, len(conds) - 0.4)
        ax.set_title(title, fontsize=10)
    axes[0, 0].set_ylabel(f"change against {reference} [%]")
    fig.suptitle("Per draw (dots), median (bar) and 2.5-97.5 % over draws (line)", fontsize=10)
    return fig


def effect_vs_parameter_figure(
    param: str,
    values: Sequence[Any],
    metrics: Sequence[tuple[str, str]],
    series: Mapping[str, Mapping[str, Mapping[Any, Sequence[float]]]],
    reference: str,
) -> Any:
    """A sweep's condition effects against one swept parameter: per metric (a panel) and
    condition, every cell's and draw's relative change against the reference at each value of
    `param` (dots; the other swept parameters pooled) and the median at each value (line).
    Numbers are placed at their value, anything else in the given order; the axis is linear
    within +-100 % and logarithmic beyond (as draw_effects_figure).

    series: {metric: {condition: {value: [change per cell and draw]}}}.
    """
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
    xs = [float(v) for v in values] if numeric else list(range(len(values)))
    span = (max(xs) - min(xs)) or 1.0
    fig, axes = _figure(3.2 * len(metrics), 3.8, 1, len(metrics), sharey=True)
    rng = np.random.default_rng(0)  # a fixed horizontal jitter: reruns give the same SVG
    for ax, (key, title) in zip(axes[0], metrics, strict=True):
        conds = list(series.get(key, {}))
        for i, c in enumerate(conds):
            mids_x, mids = [], []
            for x, v in zip(xs, values, strict=True):
                got = np.array(series[key][c].get(v, []), dtype=np.float64) * 100
                if got.size == 0:
                    continue
                jitter = rng.uniform(-0.02, 0.02, got.size) * span
                ax.plot(x + jitter, got, "o", ms=3.5, color=colour(i), alpha=0.6)
                mids_x.append(x)
                mids.append(float(np.median(got)))
            ax.plot(mids_x, mids, "-", color=colour(i), lw=1.5, label=c)
        ax.axhline(0.0, color="0.6", lw=0.8, ls="--")
        ax.set_yscale("symlog", linthresh=100.0, linscale=2.0)
        ticks = [-100, -50, -25, 0, 25, 50, 100, 300, 1000, 3000]
        ax.set_yticks(ticks, [f"{t:+d}" if t else "0" for t in ticks])
        ax.grid(axis="y", color="0.9", lw=0.6)
        if not numeric:
            ax.set_xticks(xs, [str(v) for v in values])
        ax.set_xlabel(param)
        ax.set_title(title, fontsize=10)
        if conds:
            ax.legend(fontsize=8)
    axes[0, 0].set_ylabel(f"change against {reference} [%]")
    fig.suptitle(f"Effects against {param}: per cell and draw (dots), median (line)", fontsize=10)
    return fig


__all__ = [
    "draw_effects_figure",
    "effect_vs_parameter_figure",
    "metric_bars_figure",
    "passivity_figure",
    "render",
    "sample_trial_figure",
    "spectra_figure",
    "stability_figure",
    "time_normalised_figure",
]
