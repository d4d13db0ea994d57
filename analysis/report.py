"""The study report: one self-contained HTML page (figures embedded, no outside files).

    from analysis.report import report_html
    Path("report.html").write_text(report_html(analyze_study("studies/testing")))

Sections: the study (source, protocol, order policy and seed, versions), notes, progress per
session, the main table (the paper's four metrics per condition: mean [95 % CI] and the
change against the reference) beside the paper's reported effects, the ANOVA and pairwise
tests of every metric, the figures, the excluded attempts with their reasons, and the
per-participant means.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

from analysis.metrics import METRIC_KEYS, METRIC_UNITS

if TYPE_CHECKING:
    from analysis.analyze import StudyAnalysis

_CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",sans-serif;margin:2em auto;max-width:72em;
padding:0 1em;color:#1d2330}
h1{font-size:1.6em;margin-bottom:.2em}h2{margin-top:1.8em;border-bottom:1px solid #d6dae3}
table{border-collapse:collapse;margin:.6em 0;font-variant-numeric:tabular-nums}
th,td{border:1px solid #d6dae3;padding:.25em .6em;text-align:right;vertical-align:top}
th{background:#f1f3f7}td.l,th.l{text-align:left}
.meta{color:#566074}.note{background:#fff6e0;border-left:4px solid #e0a100;padding:.5em 1em}
figure{margin:1.2em 0}figure img{max-width:100%;border:1px solid #e4e7ee}
figcaption{color:#566074;max-width:60em}.sig{font-weight:600}
"""


def _e(x: Any) -> str:
    return html.escape("" if x is None else str(x))


def _num(x: Any, digits: int = 4) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{digits}g}"


def _p(x: float | None) -> str:
    if x is None:
        return "–"
    return "< 1e-12" if x < 1e-12 else f"{x:.3g}"


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{x * 100:+.1f} %".replace("-0.0 %", "+0.0 %")


def _table(head: Sequence[str] | None, rows: Iterable[Sequence[str]], left: int = 1) -> str:
    """An HTML table (no header row if head is None); cells are already escaped; the first
    `left` columns align left."""
    cls = lambda i: ' class="l"' if i < left else ""  # noqa: E731
    out = ["<table>"]
    if head is not None:
        out.append("<tr>" + "".join(f"<th{cls(i)}>{h}</th>" for i, h in enumerate(head)) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f"<td{cls(i)}>{c}</td>" for i, c in enumerate(r)) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def display_scale(key: str) -> tuple[float, str]:
    """(factor, unit) to show a value of metric `key` in: velocities in mm/s (the files, the
    API and the --json document keep SI); the report and the console's Results page."""
    unit = METRIC_UNITS.get(key, "")
    return (1000.0, "mm/s") if unit == "m/s" else (1.0, unit)


def _mean_ci(cell: dict[str, Any], key: str) -> str:
    k, _ = display_scale(key)
    mean, lo, hi = cell.get("mean"), cell.get("ci_low"), cell.get("ci_high")
    if mean is None:
        return "–"
    ci = "" if lo is None or hi is None else f" [{lo * k:.4g}, {hi * k:.4g}]"
    return f"{mean * k:.4g}{ci}"


def main_table(a: StudyAnalysis, metrics: Sequence[tuple[str, str]]) -> str:
    """Per condition: n, then each metric's mean [95 % CI] and its change vs the reference."""
    doc = a.document
    head = ["condition", "participants", "trials", "excluded"]
    for key, title in metrics:
        head += [f"{_e(title)} [{_e(display_scale(key)[1])}]", f"vs {_e(a.reference)}"]
    rows = []
    for c in a.conditions:
        cell = doc["conditions"][c]
        r = [_e(c), str(cell["n_participants"]), str(cell["n_trials"]), str(len(cell["excluded"]))]
        for key, _ in metrics:
            change = "reference" if c == a.reference else _pct(doc["effects"][key][c])
            r += [_mean_ci(cell[key], key), change]
        rows.append(r)
    return _table(head, rows)


def _pair_p(a: StudyAnalysis, key: str, x: str, y: str) -> float | None:
    for p in a.document["pairwise"].get(key, []):
        if {p["a"], p["b"]} == {x, y}:
            return p["p_bonferroni"]
    return None


def paper_table(a: StudyAnalysis) -> str:
    """The paper's reported changes against C1 beside this study's (conditions by name)."""
    from analysis.analyze import PAPER_DIRECTIONS, PAPER_EFFECTS, PAPER_METRICS, REFERENCE

    if REFERENCE not in a.conditions:
        return "<p>The protocol has no C1, so the paper's comparisons against C1 do not apply.</p>"
    titles = dict(PAPER_METRICS)
    rows = []
    for key, cond, change, text in PAPER_EFFECTS:
        if cond in a.conditions:
            rows.append(
                [
                    _e(titles[key]),
                    _e(f"{cond} vs C1"),
                    _pct(change),
                    _pct(a.document["effects"][key][cond]),
                    _p(_pair_p(a, key, REFERENCE, cond)),
                    _e(text),
                ]
            )
    for key, cond, sign in PAPER_DIRECTIONS:
        if cond in a.conditions:
            rows.append(
                [
                    _e(titles[key]),
                    _e(f"{cond} vs C1"),
                    "lower" if sign < 0 else "higher",
                    _pct(a.document["effects"][key][cond]),
                    _p(_pair_p(a, key, REFERENCE, cond)),
                    "direction only (no number in the paper)",
                ]
            )
    head = ["metric", "comparison", "paper", "this study", "p (Bonferroni)", "paper's statement"]
    return _table(head, rows, left=6) + (
        "<p class=meta>Paper: Güler et al. 2022, 12 participants × 3 conditions × 4 repetitions, "
        "one-way repeated-measures ANOVA, p = 0.001 as the threshold. This study: the change of "
        "the population mean of participants' means; p of the paired t-test.</p>"
    )


def _figure_html(name: str, title: str, caption: str, png: bytes) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure id="fig-{_e(name)}"><img alt="{_e(title)}" src="data:image/png;base64,{data}">'
        f"<figcaption><b>{_e(title)}.</b> {_e(caption)} "
        f"(figures/{_e(name)}.png, .svg)</figcaption></figure>"
    )


def _conditions_table(a: StudyAnalysis) -> str:
    rows = []
    for c in a.context.conditions:
        params = []
        for p in ("m", "b", "alpha"):
            v = c.get(p)
            params.append(
                _e(", ".join(f"{k} {x:g}" for k, x in v.items()) if isinstance(v, dict) else v)
            )
        rows.append(
            [_e(c.get("name")), _e(c.get("controller")), _e(c.get("schedule")), *params,
             _e(c.get("description", ""))]
        )  # fmt: skip
    head = ["condition", "controller", "schedule", "m", "b [N s/m]", "alpha", "description"]
    return _table(head, rows, left=7)


def report_html(a: StudyAnalysis) -> str:
    """The whole report as one HTML document (UTF-8 text)."""
    from analysis.analyze import PAPER_METRICS

    ctx = a.context
    doc = a.document
    parts = [
        "<!doctype html><html lang=en><meta charset=utf-8>",
        f"<title>phrilab study report: {_e(ctx.protocol)}</title><style>{_CSS}</style>",
        f"<h1>Study report: {_e(ctx.protocol)}</h1>",
        f"<p class=meta>{_e(ctx.kind)} <code>{_e(ctx.source)}</code> · analysed "
        f"{_e(a.created_utc)} by phrilab {_e(a.software_version)} · data written by phrilab "
        f"{_e(', '.join(ctx.software_versions) or 'unknown')}</p>",
    ]
    if a.notes:
        parts.append(
            "<div class=note><b>Notes</b><ul>"
            + "".join(f"<li>{_e(n)}</li>" for n in a.notes)
            + "</ul></div>"
        )
    parts.append("<h2>Study</h2>")
    design = [
        ["conditions", _e(", ".join(a.conditions))],
        ["repetitions", _e(ctx.repetitions)],
        ["order policy", _e(ctx.order_policy)],
        ["seed", _e(ctx.seed)],
        ["reference condition", _e(a.reference)],
        ["sessions", _e(len(ctx.sessions))],
        ["attempts", _e(len(a.rows))],
        ["metrics", _e(f"band {a.config.band_hz[0]:g}-{a.config.band_hz[1]:g} Hz, "
                       f"{a.config.window} window, Contact ≥ {a.config.min_contact_s:g} s")],
    ]  # fmt: skip
    if ctx.target_depth_m is not None:
        design.append(["target depth", _e(f"{ctx.target_depth_m * 1000:g} mm")])
    if ctx.spec:
        spec = ctx.spec
        design.append(
            ["simulation", _e(", ".join(f"{k} {v}" for k, v in spec.items() if k != "conditions"))]
        )
    parts.append(_table(None, design, left=2))
    parts.append(_conditions_table(a))
    parts.append("<h2>Progress</h2>")
    parts.append(
        _table(
            ["session", "participant", "status", "slots", "valid slots", "attempts"],
            (
                [
                    _e(s["session"]),
                    _e(s["participant"]),
                    _e(s["status"]),
                    _e(s["slots"]),
                    _e(s["valid_slots"]),
                    _e(s["attempts"]),
                ]
                for s in a.progress
            ),  # fmt: skip
            left=3,
        )
    )
    parts.append("<h2>Main result</h2>")
    parts.append(
        "<p>Per condition: population mean of the participants' means with its 95 % "
        "t confidence interval, and the change of that mean against "
        f"{_e(a.reference)}.</p>"
    )
    parts.append(main_table(a, PAPER_METRICS))
    parts.append("<h3>Against the paper</h3>")
    parts.append(paper_table(a))
    parts.append("<h2>Repeated-measures ANOVA</h2>")
    parts.append(
        f"<p>One-way, condition as the factor, over the {len(a.anova_participants)} "
        "participants with a valid trial in every condition"
        + (f": {_e(', '.join(a.anova_participants))}" if a.anova_participants else "")
        + ". Greenhouse–Geisser and Huynh–Feldt corrections scale both degrees of freedom.</p>"
    )
    parts.append(
        _table(
            ["metric", "n", "F", "df1", "df2", "p", "ε GG", "p GG", "ε HF", "p HF", "partial η²"],
            (
                [
                    _e(r["metric"]),
                    _num(r["n_participants"]),
                    _num(r["f"]),
                    _num(r["df1"]),
                    _num(r["df2"]),
                    _p(r["p"]),
                    _num(r["eps_gg"], 3),
                    _p(r["p_gg"]),
                    _num(r["eps_hf"], 3),
                    _p(r["p_hf"]),
                    _num(r["partial_eta_squared"], 3),
                ]
                for r in a.anova
            ),  # fmt: skip
        )
    )
    parts.append("<h3>Pairwise paired t-tests (Bonferroni)</h3>")
    parts.append(
        _table(
            ["metric", "a", "b", "mean a − b", "t", "df", "p", "p Bonferroni", "d_z"],
            (
                [
                    _e(r["metric"]),
                    _e(r["a"]),
                    _e(r["b"]),
                    _num(r["mean_difference"]),
                    _num(r["t"]),
                    _num(r["df"]),
                    _p(r["p"]),
                    ("<span class=sig>" + _p(r["p_bonferroni"]) + " *</span>")
                    if r["significant"]
                    else _p(r["p_bonferroni"]),
                    _num(r["dz"], 3),
                ]
                for r in a.pairwise
            ),  # fmt: skip
            left=3,
        )
        + "<p class=meta>* p &lt; 0.001, the paper's threshold.</p>"
    )
    parts.append("<h2>Figures</h2>")
    parts += [_figure_html(f.name, f.title, f.caption, f.png) for f in a.figures.values()]
    parts.append("<h2>Excluded attempts</h2>")
    ex = a.excluded
    if ex:
        parts.append(
            _table(
                ["participant", "session", "condition", "slot", "attempt", "reason"],
                (
                    [
                        _e(e["participant"]),
                        _e(e["session"]),
                        _e(e["condition"]),
                        _e(e["slot"]),
                        _e(e["attempt"]),
                        _e(e["reason"]),
                    ]
                    for e in ex
                ),  # fmt: skip
                left=3,
            )
        )
    else:
        parts.append("<p>None: every attempt counts.</p>")
    parts.append("<h2>All metrics per condition</h2>")
    all_metrics = [(k, k) for k in METRIC_KEYS]
    parts.append(main_table(a, all_metrics))
    parts.append("<details><summary>Per-participant means</summary>")
    parts.append(
        _table(
            [
                "participant",
                "condition",
                "trials",
                *(f"{_e(k)} [{_e(display_scale(k)[1])}]" for k in METRIC_KEYS),
            ],
            (
                [_e(r["participant"]), _e(r["condition"]), _e(r["n_trials"])]
                + [
                    _num(None if r.get(k) is None else r[k] * display_scale(k)[0])
                    for k in METRIC_KEYS
                ]
                for r in a.participant_means
            ),
            left=2,
        )
    )
    parts.append("</details>")
    parts.append(
        "<h2>Files</h2><p>trials.csv / trials.parquet (one row per attempt), "
        "participant_means.csv, condition_summary.csv, anova.csv, pairwise.csv, dictionary.csv "
        "(every column's unit and meaning), analysis.json (the <code>--json</code> document), "
        "provenance.json, figures/*.png and *.svg. See docs/analysis.md.</p>"
    )
    parts.append(
        "<details><summary>analysis.json</summary><pre>"
        + _e(json.dumps(doc, indent=1))
        + "</pre></details></html>"
    )
    return "\n".join(parts)


__all__ = ["main_table", "paper_table", "report_html"]
