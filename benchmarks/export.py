"""`phrilab bench export`: export time of a simulated study (default: paper-testing, 12
participants x 3 conditions x 4 repetitions = 144 trials, ~1 M samples).

The study is simulated into a scratch folder (about 10 s per 144 trials on 2 cores) unless
`--study DIR` names one `phrilab simulate` wrote; it is imported into a fresh SQLite
database, then exported in each format to files (`export_database`) and as the API streams
it (`stream_export`, bytes read and dropped). Times are wall-clock; sizes are bytes on disk.

    phrilab bench export --json
    phrilab simulate --preset paper-testing --out /tmp/study
    phrilab bench export --study /tmp/study       # reuses the simulated study
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--study", metavar="DIR", help="a simulated study folder (reused)")
    parser.add_argument("--preset", default="paper-testing", help="preset simulated if no --study")
    parser.add_argument("--participants", type=int, metavar="N", help="override the preset")
    parser.add_argument("--reps", type=int, metavar="R", help="override the preset")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=0, help="simulation workers (0: per CPU)")
    parser.add_argument(
        "--formats", default="sqlite,csv,parquet", help="comma-separated formats to time"
    )
    parser.add_argument("--no-stream", action="store_true", help="skip the streamed exports")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from controller.errors import InputError
    from server.export import parse_format

    formats = [parse_format(f.strip()) for f in args.formats.split(",") if f.strip()]
    if not formats:
        raise InputError("--formats: give at least one format")
    study = Path(args.study) if args.study else None
    result = measure(
        study,
        preset=args.preset,
        participants=args.participants,
        reps=args.reps,
        seed=args.seed,
        jobs=args.jobs,
        formats=[f.value for f in formats],
        stream=not args.no_stream,
    )
    if args.json:
        print(json.dumps(result))
        return 0
    sim = "" if result["simulate_s"] is None else f", simulated in {result['simulate_s']:.1f} s"
    print(
        f"export: {result['trials']} trials, {result['samples']} samples{sim}; "
        f"imported into SQLite in {result['import_s']:.1f} s "
        f"({result['db_bytes'] / 1e6:.1f} MB database)"
    )
    print(f"{'':24}{'time, s':>9}{'size, MB':>10}{'files':>7}")
    for fmt, row in result["exports"].items():
        print(f"{'export ' + fmt:24}{row['s']:9.2f}{row['bytes'] / 1e6:10.1f}{row['files']:7d}")
    for fmt, row in result["streams"].items():
        print(f"{'stream ' + fmt:24}{row['s']:9.2f}{row['bytes'] / 1e6:10.1f}{1:7d}")
    print(f"peak resident memory of this process: {result['peak_rss_mb']:.0f} MB")
    return 0


def measure(
    study: Path | None,
    *,
    preset: str = "paper-testing",
    participants: int | None = None,
    reps: int | None = None,
    seed: int = 1,
    jobs: int = 0,
    formats: list[str] | None = None,
    stream: bool = True,
) -> dict[str, Any]:
    """Simulate (unless `study` is given), import, export; figures as `--json` prints them."""
    import resource
    import tempfile
    import time

    from server.db import make_engine, make_sessionmaker
    from server.export import export_database, stream_export
    from server.importer import import_study
    from server.migrate import upgrade
    from server.settings import sqlite_url

    formats = formats or ["sqlite", "csv", "parquet"]
    with tempfile.TemporaryDirectory(prefix="phrilab-bench-export-") as scratch:
        root = Path(scratch)
        simulate_s = None
        if study is None:
            from analysis.study import preset as make_spec
            from analysis.study import simulate_study, write_study

            spec = make_spec(preset, seed=seed, participants=participants, reps=reps)
            t0 = time.perf_counter()
            study = write_study(simulate_study(spec, jobs=jobs), root / "study")
            simulate_s = time.perf_counter() - t0

        db_path = root / "phrilab.db"
        url = sqlite_url(db_path)
        upgrade(url)
        engine = make_engine(url)
        try:
            t0 = time.perf_counter()
            imported = import_study(engine, study)
            import_s = time.perf_counter() - t0
            maker = make_sessionmaker(engine)
            exports: dict[str, Any] = {}
            for fmt in formats:
                out = root / f"export-{fmt}" / ("study.sqlite" if fmt == "sqlite" else "study")
                with maker() as db:
                    t0 = time.perf_counter()
                    result = export_database(db, fmt, out)
                    elapsed = time.perf_counter() - t0
                exports[fmt] = {"s": elapsed, "bytes": result.n_bytes, "files": len(result.files)}
                if fmt == "sqlite":
                    result.path.unlink()  # keep the scratch folder's footprint down
            streams: dict[str, Any] = {}
            if stream:
                for fmt in formats:
                    with maker() as db:
                        t0 = time.perf_counter()
                        pieces = stream_export(db, fmt, work_dir=root / "stream")
                        n = sum(len(p) for p in pieces)
                        streams[fmt] = {"s": time.perf_counter() - t0, "bytes": n}
            db_bytes = db_path.stat().st_size
        finally:
            engine.dispose()
    return {
        "trials": imported.n_trials,
        "samples": imported.n_samples,
        "simulate_s": simulate_s,
        "import_s": import_s,
        "db_bytes": db_bytes,
        "exports": exports,
        "streams": streams,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
