"""`phrilab analyze`: a study's statistics, tables, figures and report (docs/analysis.md).

    phrilab simulate --preset paper-testing --seed 1 --out studies/testing
    phrilab analyze studies/testing --out results/testing --json
    phrilab analyze data/phrilab.db --protocol "Drilling study" --out results/drilling
    phrilab analyze exports/study-parquet --out results/export     # or the zip, or a .sqlite
    phrilab analyze --out results/station    # PHRILAB_DATABASE_URL, else data_dir/phrilab.db

SOURCE: a `phrilab simulate` folder, a `phrilab export` (csv/parquet folder, its zip, sqlite
file), a station database file or URL. --out is a new (or empty) folder.
"""

from __future__ import annotations

import argparse
import json
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "source",
        nargs="?",
        metavar="SOURCE",
        help="study folder, export (folder, zip, .sqlite), database file or URL "
        "(default: PHRILAB_DATABASE_URL, else data_dir/phrilab.db)",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="new (or empty) folder")
    parser.add_argument(
        "--protocol", metavar="ID|NAME", help="which protocol, when the data hold several"
    )
    parser.add_argument(
        "--window",
        choices=("hann", "boxcar"),
        default="hann",
        help="FFT window of the oscillation metric (default: %(default)s)",
    )
    parser.add_argument("--no-figures", action="store_true", help="tables and report only")
    parser.add_argument("--json", action="store_true", help="print the result document as JSON")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from analysis.analyze import PAPER_METRICS, analyze_study, write_analysis
    from analysis.metrics import MetricsConfig
    from controller.errors import InputError

    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"output folder {out} exists and is not empty (never overwritten)")
    source = args.source
    if source is None:
        from server.settings import get_settings

        source = get_settings().database_url
    with tqdm(unit="trial", desc="analysing", file=sys.stderr, disable=None) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        analysis = analyze_study(
            source,
            protocol=args.protocol,
            figures=not args.no_figures,
            progress=progress,
            config=MetricsConfig(window=args.window),
        )
    write_analysis(analysis, out)
    for note in analysis.notes:
        print(f"note: {note}", file=sys.stderr)
    if args.json:
        print(json.dumps(analysis.document, allow_nan=False))
        return 0
    doc = analysis.document
    n_valid = sum(r["valid"] for r in analysis.rows)
    print(
        f"{analysis.context.protocol}: {len(analysis.rows)} attempts, {n_valid} counted, "
        f"{len(analysis.anova_participants)} participants in the ANOVA -> {out}/report.html"
    )
    print(f"{'condition':>10}  " + "  ".join(f"{t:>24}" for _, t in PAPER_METRICS))
    for c in analysis.conditions:
        cells = []
        for key, _ in PAPER_METRICS:
            s = doc["conditions"][c][key]
            k = 1000.0 if key.endswith("_mps") else 1.0
            if s["mean"] is None:
                cells.append("-")
            elif s["ci_low"] is None:
                cells.append(f"{s['mean'] * k:.4g}")
            else:
                cells.append(f"{s['mean'] * k:.4g} [{s['ci_low'] * k:.3g}, {s['ci_high'] * k:.3g}]")
        print(f"{c:>10}  " + "  ".join(f"{x:>24}" for x in cells))
    for key, title in PAPER_METRICS:
        a = doc["anova"][key]
        if a is not None:
            print(
                f"  {title}: F({a['df1']:g}, {a['df2']:g}) = {a['f']:.3g}, p = {a['p']:.3g}, "
                f"p_GG = {a['p_gg']:.3g}"
            )
    return 0
