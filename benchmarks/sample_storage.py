"""Sample storage: chunked blobs (raw / zlib-1) against one row per sample, for a whole study.

    .venv/bin/python benchmarks/sample_storage.py                    # SQLite, 144 trials x 15 s
    .venv/bin/python benchmarks/sample_storage.py --start-postgres   # and a throwaway PostgreSQL
    .venv/bin/python benchmarks/sample_storage.py --postgres-url postgresql://u@host/empty_db

Writes the way the recorder does: one append (and commit) per second of a trial. Each approach
gets a fresh database; every trial is read back and compared byte for byte. Records are
synthetic but shaped like real ones (smooth motion, noisy forces, constant parameters,
piecewise-constant labels), which matters for the compression figures.

Figures: insert and load time (s, wall), database size (MB); rows/s.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

APPROACHES = ("chunks-shuffle", "chunks-zlib", "chunks-raw", "rows")


@dataclass
class Figures:
    backend: str
    approach: str
    n_trials: int
    n_samples: int
    insert_s: float
    load_s: float
    size_mb: float

    @property
    def row(self) -> str:
        rate = self.n_samples / self.insert_s / 1e3
        return (
            f"{self.backend:<10} {self.approach:<15} {self.n_samples:>10,} {self.insert_s:>9.2f} "
            f"{rate:>9.0f} {self.load_s:>8.2f} {self.size_mb:>9.1f}"
        )


HEADER = (
    f"{'backend':<10} {'approach':<15} {'samples':>10} {'insert s':>9} {'k rows/s':>9} "
    f"{'load s':>8} {'size MB':>9}"
)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=144, help="trials in the study")
    parser.add_argument("--seconds", type=float, default=15.0, help="length of one trial, s")
    parser.add_argument("--rate-hz", type=int, default=500, help="loop rate, Hz")
    parser.add_argument(
        "--approaches", default=",".join(APPROACHES), help=f"comma-separated of {APPROACHES}"
    )
    parser.add_argument("--postgres-url", help="an empty PostgreSQL database to use as well")
    parser.add_argument(
        "--start-postgres", action="store_true", help="start a throwaway PostgreSQL (tests/pg.py)"
    )
    parser.add_argument("--json", action="store_true", help="print figures as JSON")


def run(args: argparse.Namespace) -> int:
    approaches = [a.strip() for a in args.approaches.split(",") if a.strip()]
    unknown = set(approaches) - set(APPROACHES)
    if unknown:
        raise SystemExit(f"unknown approach(es): {', '.join(sorted(unknown))}")
    n_per_trial = int(round(args.seconds * args.rate_hz))
    study = Study(args.trials, n_per_trial, args.rate_hz)
    results: list[Figures] = []
    if not args.json:
        print(
            f"{args.trials} trials x {n_per_trial} records ({args.seconds:g} s at "
            f"{args.rate_hz} Hz) = {study.n_samples:,} samples, "
            f"{study.n_samples * 144 / 1e6:.0f} MB of raw records"
        )

    codecs = codec_figures(study)
    if not args.json:
        print("codec            ratio  encode MB/s  decode MB/s  (1 s pieces, first 12 trials)")
        for c in codecs:
            speeds = f"{c['encode_mbps']:>12.0f} {c['decode_mbps']:>12.0f}"
            speeds = speeds if c["ratio"] > 1 else ""
            print(f"{c['codec']:<15} {c['ratio']:>6.2f} {speeds}")
        print(HEADER)

    def report(fig: Figures) -> None:
        results.append(fig)
        if not args.json:
            print(fig.row, flush=True)

    with tempfile.TemporaryDirectory(prefix="phrilab-bench-") as scratch:
        for approach in approaches:
            url = "sqlite:///" + str(Path(scratch) / f"{approach}.db")
            report(measure("sqlite", url, approach, study))
        pg_urls: list[Callable[[], str]] = []
        server = None
        if args.start_postgres:
            sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
            from pg import PostgresServer

            server = PostgresServer.start()
            pg_urls.append(lambda: server.create_database("bench"))
        if args.postgres_url:
            pg_urls.append(lambda: args.postgres_url)
        try:
            for make_url in pg_urls:
                for approach in approaches:
                    url = make_url()
                    try:
                        report(measure("postgresql", url, approach, study))
                    finally:
                        if server is not None and url != args.postgres_url:
                            server.drop_database(url)
                        elif args.postgres_url:
                            _drop_all(url)
        finally:
            if server is not None:
                server.stop()
    if args.json:
        print(json.dumps({"codecs": codecs, "storage": [asdict(r) for r in results]}, indent=2))
    return 0


# ---------------------------------------------------------------------------- synthetic study


class Study:
    """Deterministic synthetic records: `trial(i)` is the same array every call."""

    def __init__(self, n_trials: int, n_per_trial: int, rate_hz: int) -> None:
        self.n_trials, self.n_per_trial, self.rate_hz = n_trials, n_per_trial, rate_hz
        self.n_samples = n_trials * n_per_trial

    def trial(self, index: int) -> np.ndarray:
        from controller.wire import empty_records

        n, dt = self.n_per_trial, 1.0 / self.rate_hz
        rng = np.random.default_rng(index)
        rec = empty_records(n)
        seq0 = 1_000_000 + index * (n + 2_000)
        rec["seq"] = seq0 + np.arange(n)
        rec["t_s"] = rec["seq"] * dt
        rec["trial_id"] = index + 1
        t = np.arange(n) * dt
        t_contact = 0.45 * n * dt
        s = np.clip(t / t_contact, 0, 1)
        approach = 0.10 * (10 * s**3 - 15 * s**4 + 6 * s**5)  # minimum jerk, 10 cm
        drilled = np.clip(t - t_contact, 0, None) * 0.0015
        x = approach + drilled
        v = np.gradient(x, dt)
        contact = t >= t_contact
        rec["x_m"] = x + rng.normal(0, 2e-6, n)
        rec["v_mps"] = v + rng.normal(0, 2e-4, n)
        rec["v_adm_mps"] = v + rng.normal(0, 1e-4, n)
        rec["v_ref_mps"] = rec["v_adm_mps"]
        vibration = np.where(contact, 1.5 * np.sin(2 * np.pi * 33.0 * t), 0.0)
        rec["f_int_n"] = 20.0 * contact + vibration + rng.normal(0, 0.3, n)
        rec["f_h_n"] = 300.0 * v + 22.0 * contact + rng.normal(0, 0.4, n)
        rec["m"] = 50.0
        b = np.where(contact, 400.0, np.where(t > 0.5, 200.0, 300.0))
        rec["b_nspm"] = b
        rec["alpha"] = np.where(contact, 0.85, 1.0)
        rec["depth_m"] = drilled
        rec["energy_j"] = np.cumsum(np.abs(rec["f_h_n"] * v)) * dt
        logits = (
            rng.normal(0, 0.3, (n, 3))
            + np.stack([~contact & (t < 0.5), ~contact & (t >= 0.5), contact], axis=1) * 4.0
        )
        p = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
        rec["p_idle"], rec["p_driving"], rec["p_contact"] = p[:, 0], p[:, 1], p[:, 2]
        rec["compute_us"] = rng.normal(45, 6, n)
        rec["lateness_us"] = np.abs(rng.normal(0, 30, n))
        rec["robot_seq"] = (seq0 + np.arange(n)) % 2**32
        label = np.where(contact, 2, np.where(t > 0.5, 1, 0))
        rec["raw_label"] = label
        rec["label"] = label
        rec["truth"] = label
        rec["phase"] = np.where(contact, 4, 3)
        return rec

    def pieces(self, index: int) -> Iterator[np.ndarray]:
        """One trial as the recorder sees it: one second of records at a time."""
        records = self.trial(index)
        for start in range(0, len(records), self.rate_hz):
            yield records[start : start + self.rate_hz]


# ---------------------------------------------------------------------------- approaches


def codec_figures(study: Study, n_trials: int = 12) -> list[dict[str, Any]]:
    """Size ratio and speed of each codec on 1 s pieces (zlib-6 for reference only)."""
    import zlib

    pieces = [p.tobytes() for i in range(min(n_trials, study.n_trials)) for p in study.pieces(i)]
    raw_bytes = sum(len(p) for p in pieces)

    def shuffled(p: bytes) -> bytes:  # byte-plane transpose, as blosc does
        return np.frombuffer(p, np.uint8).reshape(-1, 144).T.tobytes()

    def unshuffled(p: bytes) -> bytes:
        return np.frombuffer(p, np.uint8).reshape(144, -1).T.tobytes()

    variants: list[tuple[str, Callable[[bytes], bytes], Callable[[bytes], bytes]]] = [
        ("none", lambda p: p, lambda p: p),
        ("zlib-1", lambda p: zlib.compress(p, 1), zlib.decompress),
        ("zlib-6", lambda p: zlib.compress(p, 6), zlib.decompress),
        (
            "shuffle+zlib-1",
            lambda p: zlib.compress(shuffled(p), 1),
            lambda p: unshuffled(zlib.decompress(p)),
        ),
    ]
    out = []
    for name, encode, decode in variants:
        start = time.perf_counter()
        packed = [encode(p) for p in pieces]
        encode_s = time.perf_counter() - start
        start = time.perf_counter()
        restored = [decode(p) for p in packed]
        decode_s = time.perf_counter() - start
        if restored != pieces:
            raise AssertionError(f"codec {name} did not round-trip")
        out.append(
            {
                "codec": name,
                "ratio": raw_bytes / sum(len(p) for p in packed),
                "encode_mbps": raw_bytes / 1e6 / max(encode_s, 1e-9),
                "decode_mbps": raw_bytes / 1e6 / max(decode_s, 1e-9),
            }
        )
    return out


def measure(backend: str, url: str, approach: str, study: Study) -> Figures:
    from server.db import make_engine, make_sessionmaker
    from server.migrate import upgrade

    upgrade(url)
    engine = make_engine(url)
    try:
        trial_ids = _make_trials(make_sessionmaker(engine), study.n_trials)
        if approach == "rows":
            insert_s, load_s = _rows(engine, study, trial_ids)
        else:
            insert_s, load_s = _chunks(engine, study, trial_ids, approach.split("-")[1])
        size_mb = _size_mb(engine, approach) / 1e6
    finally:
        engine.dispose()
    return Figures(backend, approach, study.n_trials, study.n_samples, insert_s, load_s, size_mb)


def _make_trials(sessionmaker: Any, n_trials: int) -> list[int]:
    from server.models import Participant, Protocol, StudySession, Trial
    from server.orders import OrderPolicy

    with sessionmaker() as session:
        protocol = Protocol(
            name="bench",
            conditions=[{"name": "C1"}],
            repetitions=n_trials,
            order_policy=OrderPolicy.SHARED,
            seed=0,
        )
        study_session = StudySession(
            participant=Participant(code="B01"),
            protocol=protocol,
            condition_order=["C1"] * n_trials,
            order_seed=0,
            order_inputs={},
        )
        trials = [
            Trial(
                session=study_session,
                slot=i,
                condition_name="C1",
                condition={"name": "C1"},
                target_depth_m=0.005,
            )
            for i in range(n_trials)
        ]
        session.add_all(trials)
        session.commit()
        return [t.id for t in trials]


def _chunks(
    engine: Any, study: Study, trial_ids: list[int], codec_name: str
) -> tuple[float, float]:
    from server.db import make_sessionmaker
    from server.samples import Codec, append_samples, load_samples

    codec = {"shuffle": Codec.SHUFFLE_ZLIB, "zlib": Codec.ZLIB, "raw": Codec.RAW}[codec_name]
    sessionmaker = make_sessionmaker(engine)
    insert_s = 0.0
    for i, trial_id in enumerate(trial_ids):
        pieces = list(study.pieces(i))
        start = time.perf_counter()
        with sessionmaker() as session:
            for piece in pieces:
                append_samples(session, trial_id, piece, codec=codec)
                session.commit()
        insert_s += time.perf_counter() - start
    load_s = 0.0
    for i, trial_id in enumerate(trial_ids):
        start = time.perf_counter()
        with sessionmaker() as session:
            loaded = load_samples(session, trial_id)
        load_s += time.perf_counter() - start
        _check(loaded, study.trial(i))
    return insert_s, load_s


def _samples_table() -> Any:
    """The alternative: one row per cycle, one real column per record field."""
    import sqlalchemy as sa

    from controller.wire import RECORD_DTYPE

    def column(name: str) -> sa.Column[Any]:
        kind = RECORD_DTYPE.fields[name][0]  # type: ignore[index]
        if kind.kind == "f":
            return sa.Column(name, sa.Float() if kind.itemsize == 8 else sa.REAL(), nullable=False)
        small = kind.itemsize == 1
        return sa.Column(name, sa.SmallInteger() if small else sa.BigInteger(), nullable=False)

    metadata = sa.MetaData()
    return sa.Table(
        "samples",
        metadata,
        sa.Column("trial", sa.Integer, nullable=False),  # trials.id (FK left out: no effect)
        *[column(n) for n in RECORD_DTYPE.names or ()],
        sa.PrimaryKeyConstraint("trial", "seq"),
    )


def _rows(engine: Any, study: Study, trial_ids: list[int]) -> tuple[float, float]:
    import sqlalchemy as sa

    from controller.wire import RECORD_DTYPE

    table = _samples_table()
    with engine.begin() as conn:
        table.create(conn)
    names = ["trial", *(RECORD_DTYPE.names or ())]
    postgres = engine.dialect.name == "postgresql"
    insert_sql = (
        f"INSERT INTO samples ({', '.join(names)}) VALUES ({', '.join('?' for _ in names)})"
    )
    copy_sql = f"COPY samples ({', '.join(names)}) FROM STDIN"
    insert_s = 0.0
    raw = engine.raw_connection()
    try:
        for i, trial_id in enumerate(trial_ids):
            pieces = list(study.pieces(i))
            start = time.perf_counter()
            for piece in pieces:  # the best each driver offers: executemany / COPY
                rows = [(trial_id, *r) for r in piece.tolist()]
                cursor = raw.cursor()
                if postgres:
                    with cursor.copy(copy_sql) as copy:
                        for row in rows:
                            copy.write_row(row)
                else:
                    cursor.executemany(insert_sql, rows)
                cursor.close()
                raw.commit()
            insert_s += time.perf_counter() - start
    finally:
        raw.close()
    load_s = 0.0
    select_sql = sa.text(
        f"SELECT {', '.join(RECORD_DTYPE.names or ())} FROM samples WHERE trial = :t ORDER BY seq"
    )
    for i, trial_id in enumerate(trial_ids):
        start = time.perf_counter()
        with engine.connect() as conn:
            rows = conn.execute(select_sql, {"t": trial_id}).all()
        loaded = np.array([tuple(r) for r in rows], dtype=RECORD_DTYPE)
        load_s += time.perf_counter() - start
        _check(loaded, study.trial(i))
    return insert_s, load_s


def _check(loaded: np.ndarray, expected: np.ndarray) -> None:
    if loaded.tobytes() != expected.tobytes():
        raise AssertionError("a trial did not read back byte for byte")


def _size_mb(engine: Any, approach: str) -> float:
    """Bytes the sample data takes: the whole SQLite file; the PostgreSQL table with its TOAST
    and indexes."""
    with engine.connect() as conn:
        if engine.dialect.name == "sqlite":
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
            path = engine.url.database
            return float(os.path.getsize(path))
        table = "samples" if approach == "rows" else "sample_chunks"
        return float(conn.exec_driver_sql(f"SELECT pg_total_relation_size('{table}')").scalar())


def _drop_all(url: str) -> None:
    import sqlalchemy as sa

    from server.db import make_engine

    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(sa.text("DROP SCHEMA public CASCADE"))
            conn.execute(sa.text("CREATE SCHEMA public"))
    finally:
        engine.dispose()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    configure(parser)
    raise SystemExit(run(parser.parse_args()))
