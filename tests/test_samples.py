"""Sample chunks: blob round trip with real RECORD_DTYPE records, append/load ordering, gap
bookkeeping, refusal to overwrite. Database tests run on SQLite and PostgreSQL."""

from __future__ import annotations

import threading
import zlib
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from controller.errors import InputError
from controller.wire import RECORD_DTYPE, SCHEMA_VERSION, empty_records
from server.models import (
    Participant,
    Protocol,
    SampleChunk,
    StudySession,
    Trial,
)
from server.orders import OrderPolicy
from server.samples import (
    HEADER,
    Codec,
    append_samples,
    decode_chunk,
    encode_chunk,
    iter_samples,
    load_samples,
    record_gap,
    sample_gaps,
)


def make_records(seqs: np.ndarray | range, seed: int = 0) -> np.ndarray:
    """Records with every field filled (so a byte slip in any field shows up)."""
    seq = np.asarray(seqs, dtype=np.uint64)
    rng = np.random.default_rng(seed)
    rec = empty_records(len(seq))
    rec["seq"] = seq
    rec["t_s"] = seq / 500.0
    rec["trial_id"] = 7
    for name in RECORD_DTYPE.names or ():
        if name in ("seq", "t_s", "trial_id"):
            continue
        kind = RECORD_DTYPE.fields[name][0]  # type: ignore[index]
        if kind.kind == "f":
            rec[name] = rng.normal(size=len(seq))
        elif kind.kind == "u":
            rec[name] = rng.integers(0, 2**16, size=len(seq))
        else:
            rec[name] = rng.integers(-1, 3, size=len(seq))
    return rec


@pytest.mark.parametrize("codec", list(Codec))
@pytest.mark.parametrize("n", [0, 1, 500])
def test_chunk_round_trip_is_exact(codec: Codec, n: int) -> None:
    records = make_records(range(1000, 1000 + n))
    records["f_h_n"][:1] = np.nan
    blob = encode_chunk(records, codec)
    back = decode_chunk(blob)
    assert back.dtype == RECORD_DTYPE
    assert back.tobytes() == records.tobytes()  # bit-exact, NaN patterns included


def test_chunk_layout_is_header_then_little_endian_records() -> None:
    records = make_records(range(3))
    blob = encode_chunk(records, Codec.RAW)
    magic, schema, codec, reserved, itemsize, n = HEADER.unpack_from(blob)
    assert (magic, schema, codec, reserved, itemsize, n) == (
        b"PHSC",
        SCHEMA_VERSION,
        0,
        0,
        RECORD_DTYPE.itemsize,
        3,
    )
    payload = blob[HEADER.size :]
    # Independent reading of the first field: u8 little-endian seq at offset 0 of each record.
    seqs = [int.from_bytes(payload[i * 144 : i * 144 + 8], "little") for i in range(3)]
    assert RECORD_DTYPE.itemsize == 144
    assert seqs == [0, 1, 2]
    zipped = encode_chunk(records, Codec.ZLIB)
    assert zlib.decompress(zipped[HEADER.size :]) == payload
    shuffled = zlib.decompress(encode_chunk(records, Codec.SHUFFLE_ZLIB)[HEADER.size :])
    # Byte plane k holds byte k of each record, records in order.
    planes = [shuffled[k * 3 : k * 3 + 3] for k in range(144)]
    assert planes == [bytes(payload[i * 144 + k] for i in range(3)) for k in range(144)]


def test_compression_shrinks_typical_records() -> None:
    records = empty_records(1000)
    records["seq"] = np.arange(1000)
    records["t_s"] = np.arange(1000) / 500
    records["m"] = 50.0
    records["b_nspm"] = 300.0
    raw = len(encode_chunk(records, Codec.RAW))
    assert len(encode_chunk(records, Codec.ZLIB)) < raw / 3
    assert len(encode_chunk(records, Codec.SHUFFLE_ZLIB)) < len(encode_chunk(records, Codec.ZLIB))


@pytest.mark.parametrize(
    ("blob", "message"),
    [
        (b"PHS", "too short"),
        (b"XXXX" + bytes(12), "not a sample chunk"),
        (HEADER.pack(b"PHSC", SCHEMA_VERSION + 1, 0, 0, 144, 0), "wire schema"),
        (HEADER.pack(b"PHSC", SCHEMA_VERSION, 0, 0, 144, 2) + bytes(144), "promises 2"),
        (HEADER.pack(b"PHSC", SCHEMA_VERSION, 1, 0, 144, 1) + b"garbage", "corrupt"),
        (HEADER.pack(b"PHSC", SCHEMA_VERSION, 2, 0, 144, 2) + zlib.compress(bytes(3)), "promises"),
        (HEADER.pack(b"PHSC", SCHEMA_VERSION, 9, 0, 144, 0), "unknown codec"),
    ],
)
def test_bad_chunks_are_refused(blob: bytes, message: str) -> None:
    with pytest.raises(InputError, match=message):
        decode_chunk(blob)


def test_only_record_arrays_are_encoded() -> None:
    with pytest.raises(InputError, match="RECORD_DTYPE"):
        encode_chunk(np.zeros(3))
    swapped = make_records(range(3)).astype(RECORD_DTYPE.newbyteorder(">"))
    with pytest.raises(InputError, match="RECORD_DTYPE"):
        encode_chunk(swapped)


# ---------------------------------------------------------------------------- in the database


@pytest.fixture
def trial_id(dbsession: Session) -> int:
    participant = Participant(code="P01")
    protocol = Protocol(
        name="paper",
        conditions=[{"name": "C1"}],
        repetitions=1,
        order_policy=OrderPolicy.SHARED,
        seed=1,
    )
    session = StudySession(
        participant=participant,
        protocol=protocol,
        condition_order=["C1"],
        order_seed=1,
        order_inputs={},
    )
    trial = Trial(
        session=session, slot=0, condition_name="C1", condition={"name": "C1"}, target_depth_m=0.005
    )
    dbsession.add(trial)
    dbsession.commit()
    return trial.id


def test_appended_samples_load_in_seq_order(dbsession: Session, trial_id: int) -> None:
    parts = [make_records(range(a, b), seed=a) for a, b in [(0, 700), (700, 2700), (2700, 2701)]]
    results = [append_samples(dbsession, trial_id, p, max_chunk_records=500) for p in parts]
    dbsession.commit()
    assert [r.n_chunks for r in results] == [2, 4, 1]
    loaded = load_samples(dbsession, trial_id)
    assert loaded.tobytes() == np.concatenate(parts).tobytes()
    assert loaded.flags.writeable
    chunks = dbsession.execute(
        select(SampleChunk.chunk_index, SampleChunk.first_seq, SampleChunk.last_seq)
        .where(SampleChunk.trial_id == trial_id)
        .order_by(SampleChunk.chunk_index)
    ).all()
    assert [tuple(c) for c in chunks] == [
        (0, 0, 499),
        (1, 500, 699),
        (2, 700, 1199),
        (3, 1200, 1699),
        (4, 1700, 2199),
        (5, 2200, 2699),
        (6, 2700, 2700),
    ]
    trial = dbsession.get(Trial, trial_id)
    assert trial is not None and trial.n_samples == 2701 and trial.n_gaps == 0
    assert sum(len(c) for c in iter_samples(dbsession, trial_id, batch_chunks=2)) == 2701


def test_load_of_a_trial_without_samples_is_empty(dbsession: Session, trial_id: int) -> None:
    loaded = load_samples(dbsession, trial_id)
    assert loaded.dtype == RECORD_DTYPE and len(loaded) == 0


def test_seq_jumps_become_gaps(dbsession: Session, trial_id: int) -> None:
    first = make_records([10, 11, 12, 15, 16])  # 13..14 missing inside one append
    second = make_records([20, 21])  # 17..19 missing between appends
    assert append_samples(dbsession, trial_id, first).gaps == [(13, 14)]
    assert append_samples(dbsession, trial_id, second).gaps == [(17, 19)]
    dbsession.commit()
    gaps = sample_gaps(dbsession, trial_id)
    assert [(g.first_seq, g.last_seq, g.n_missing) for g in gaps] == [(13, 14, 2), (17, 19, 3)]
    trial = dbsession.get(Trial, trial_id)
    assert trial is not None and trial.n_gaps == 2 and trial.n_samples == 7
    seq = load_samples(dbsession, trial_id)["seq"]
    # Independent check: stored seqs plus gap seqs are exactly the span 10..21.
    covered = set(seq.tolist()) | {s for g in gaps for s in range(g.first_seq, g.last_seq + 1)}
    assert covered == set(range(10, 22)) and len(seq) + 5 == 12


def test_reported_gap_is_not_counted_twice(dbsession: Session, trial_id: int) -> None:
    append_samples(dbsession, trial_id, make_records(range(0, 100)))
    record_gap(dbsession, trial_id, 100, 149, "stream overflow")
    result = append_samples(dbsession, trial_id, make_records(range(160, 170)))
    dbsession.commit()
    assert result.gaps == [(150, 159)]
    assert [(g.first_seq, g.last_seq, g.reason) for g in sample_gaps(dbsession, trial_id)] == [
        (100, 149, "stream overflow"),
        (150, 159, "not recorded (seq jump)"),
    ]
    trial = dbsession.get(Trial, trial_id)
    assert trial is not None and trial.n_gaps == 2


def test_stored_samples_are_never_overwritten(dbsession: Session, trial_id: int) -> None:
    append_samples(dbsession, trial_id, make_records(range(0, 100)))
    dbsession.commit()
    with pytest.raises(InputError, match="never overwritten"):
        append_samples(dbsession, trial_id, make_records(range(99, 120)))
    with pytest.raises(InputError, match="overlaps stored samples"):
        record_gap(dbsession, trial_id, 50, 60, "bogus")
    record_gap(dbsession, trial_id, 100, 110, "lost")
    with pytest.raises(InputError, match="inside a recorded gap"):
        append_samples(dbsession, trial_id, make_records(range(105, 120)))
    with pytest.raises(InputError, match="overlaps a recorded gap"):
        record_gap(dbsession, trial_id, 110, 111, "again")
    dbsession.rollback()
    assert dbsession.scalar(select(func.count()).select_from(SampleChunk)) == 1


def test_bad_appends_are_refused(dbsession: Session, trial_id: int) -> None:
    with pytest.raises(InputError, match="strictly increasing"):
        append_samples(dbsession, trial_id, make_records([3, 2]))
    with pytest.raises(InputError, match="strictly increasing"):
        append_samples(dbsession, trial_id, make_records([3, 3]))
    with pytest.raises(InputError, match="no trial"):
        append_samples(dbsession, trial_id + 1000, make_records([1]))
    with pytest.raises(InputError, match="1-D"):
        append_samples(dbsession, trial_id, make_records(range(4)).reshape(2, 2))
    assert append_samples(dbsession, trial_id, empty_records(0)).n_records == 0
    dbsession.rollback()


def test_deleting_a_trial_removes_its_chunks_and_gaps(dbsession: Session, trial_id: int) -> None:
    append_samples(dbsession, trial_id, make_records([1, 2, 5]))
    dbsession.commit()
    trial = dbsession.get(Trial, trial_id)
    dbsession.delete(trial)
    dbsession.commit()
    assert dbsession.scalar(select(func.count()).select_from(SampleChunk)) == 0
    assert sample_gaps(dbsession, trial_id) == []


def test_two_recorders_write_one_sqlite_file_at_once(tmp_path: Path) -> None:
    # Two stations' recorders on one file: WAL plus the busy timeout serialise them, none fails.
    from server.db import make_engine, make_sessionmaker
    from server.migrate import upgrade
    from server.settings import sqlite_url

    url = sqlite_url(tmp_path / "shared.db")
    upgrade(url)
    engines = [make_engine(url), make_engine(url)]
    try:
        with make_sessionmaker(engines[0])() as session:
            ids = [_trial_in(session, code) for code in ("P01", "P02")]
        errors: list[BaseException] = []

        def record(engine: Engine, trial: int) -> None:
            try:
                with make_sessionmaker(engine)() as session:
                    for k in range(30):
                        append_samples(session, trial, make_records(range(k * 50, k * 50 + 50)))
                        session.commit()
            except BaseException as exc:  # reported below
                errors.append(exc)

        threads = [
            threading.Thread(target=record, args=(e, t)) for e, t in zip(engines, ids, strict=True)
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=60)
        assert errors == []
        with make_sessionmaker(engines[1])() as session:
            for trial in ids:
                assert np.array_equal(load_samples(session, trial)["seq"], np.arange(1500))
    finally:
        for engine in engines:
            engine.dispose()


def _trial_in(dbsession: Session, code: str) -> int:
    protocol = dbsession.scalar(select(Protocol)) or Protocol(
        name="p",
        conditions=[{"name": "C1"}],
        repetitions=1,
        order_policy=OrderPolicy.SHARED,
        seed=1,
    )
    session = StudySession(
        participant=Participant(code=code),
        protocol=protocol,
        condition_order=["C1"],
        order_seed=1,
        order_inputs={},
    )
    trial = Trial(session=session, slot=0, condition_name="C1", condition={}, target_depth_m=0.005)
    dbsession.add(trial)
    dbsession.commit()
    return trial.id
