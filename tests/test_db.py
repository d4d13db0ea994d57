"""The trial database on SQLite and PostgreSQL: migrations agree with the models, constraints
protect the data, values round-trip, helpers pick the right rows."""

from __future__ import annotations

import sqlite3
from collections import Counter
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, inspect, select, text
from sqlalchemy.exc import IntegrityError, StatementError
from sqlalchemy.orm import Session

from controller.errors import InputError
from server import migrate
from server.db import (
    SQLITE_BUSY_TIMEOUT_MS,
    make_engine,
    normalise_url,
    record_software_version,
)
from server.models import (
    Base,
    ClassifierModel,
    Event,
    EventKind,
    Label,
    LabelSource,
    Participant,
    Protocol,
    SessionStatus,
    SoftwareVersion,
    StudySession,
    Subtask,
    Trial,
    TrialStatus,
    activate_model,
    active_model,
    best_labels,
    completed_participants,
)
from server.orders import OrderPolicy, make_order
from server.settings import sqlite_url

CONDITIONS = [
    {"name": "C1", "kind": "ioac", "m": 50.0, "b": 400.0},
    {"name": "C2", "kind": "adaptive-ioac", "m": 50.0, "b": {"idle": 300, "driving": 200}},
    {"name": "C3", "kind": "adaptive-foac", "alpha": [1.0, 0.85]},
]


def new_protocol(name: str = "paper", policy: OrderPolicy = OrderPolicy.SHARED) -> Protocol:
    return Protocol(name=name, conditions=CONDITIONS, repetitions=4, order_policy=policy, seed=3)


def new_session(participant: Participant, protocol: Protocol, **kwargs: Any) -> StudySession:
    order = make_order(
        protocol.condition_names,
        protocol.repetitions,
        protocol.order_policy,
        protocol.seed,
        participant_code=participant.code,
        completed_participants=0,
    )
    return StudySession(
        participant=participant,
        protocol=protocol,
        condition_order=list(order.conditions_by_slot),
        order_seed=order.rng_seed,
        order_inputs=order.provenance(),
        **kwargs,
    )


def new_trial(session: StudySession, slot: int = 0, attempt: int = 1) -> Trial:
    name = session.condition_order[slot]
    return Trial(
        session=session,
        slot=slot,
        attempt=attempt,
        condition_name=name,
        condition=session.protocol.condition(name),
        target_depth_m=session.protocol.target_depth_m or 0.005,
    )


# ---------------------------------------------------------------------------- schema


def test_migrations_agree_with_the_models(db_url: str) -> None:
    assert migrate.upgrade(db_url) == migrate.head()
    assert migrate.current(db_url) == migrate.head()
    assert migrate.schema_differences(db_url) == []


def _reflected_schema(engine: Engine) -> dict[str, Any]:
    """What autogenerate does not compare: checks, partial indexes, ON DELETE rules."""
    insp = inspect(engine)
    schema: dict[str, Any] = {}
    for table in sorted(insp.get_table_names()):
        if table == "alembic_version":
            continue
        schema[table] = {
            "checks": sorted((c["name"], c["sqltext"]) for c in insp.get_check_constraints(table)),
            "indexes": sorted(
                (
                    i["name"],
                    tuple(i["column_names"]),
                    bool(i["unique"]),
                    sorted((k, str(v)) for k, v in (i.get("dialect_options") or {}).items()),
                )
                for i in insp.get_indexes(table)
            ),
            "uniques": sorted(
                (u["name"], tuple(u["column_names"])) for u in insp.get_unique_constraints(table)
            ),
            "fks": sorted(
                (
                    f["name"],
                    tuple(f["constrained_columns"]),
                    f["referred_table"],
                    (f.get("options") or {}).get("ondelete"),
                )
                for f in insp.get_foreign_keys(table)
            ),
        }
    return schema


def test_migrated_constraints_match_create_all(db_url: str, tmp_path: Path) -> None:
    migrate.upgrade(db_url)
    migrated = make_engine(db_url)
    # The same backend, schema made straight from the models.
    if db_url.startswith("sqlite"):
        fresh = make_engine("sqlite:///" + str(tmp_path / "create_all.db"))
    else:  # a second schema in the same database
        fresh = make_engine(db_url)
        with fresh.begin() as conn:
            conn.execute(text("CREATE SCHEMA fresh"))
        fresh.dispose()
        fresh = make_engine(db_url, connect_args={"options": "-c search_path=fresh"})
    try:
        Base.metadata.create_all(fresh)
        want, have = _reflected_schema(fresh), _reflected_schema(migrated)
        assert set(have) == set(want)
        for table in want:
            assert have[table] == want[table], table
        checks = {c[0] for t in have.values() for c in t["checks"]}
        assert {"ck_trials_status", "ck_trials_invalid_has_reason", "ck_labels_onset_given"} <= (
            checks
        )
        active_index = [i for i in have["classifier_models"]["indexes"] if i[0].endswith("active")]
        assert active_index and active_index[0][2] is True
        assert "active" in str(active_index[0][3])  # partial: WHERE active
    finally:
        migrated.dispose()
        fresh.dispose()


def test_downgrade_removes_everything_and_upgrade_restores_it(db_url: str) -> None:
    migrate.upgrade(db_url)
    migrate.downgrade(db_url, "base")
    engine = make_engine(db_url)
    try:
        assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    finally:
        engine.dispose()
    assert migrate.current(db_url) is None
    migrate.upgrade(db_url)
    assert migrate.schema_differences(db_url) == []


def test_require_head_refuses_an_old_database(db_url: str) -> None:
    engine = make_engine(db_url)
    try:
        with pytest.raises(InputError, match="phrilab db upgrade"):
            migrate.require_head(engine)
        migrate.upgrade(db_url)
        migrate.require_head(engine)
    finally:
        engine.dispose()


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path: Path) -> None:
    path = tmp_path / "new" / "folder" / "phrilab.db"
    engine = make_engine(sqlite_url(path))  # creates the folder
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == SQLITE_BUSY_TIMEOUT_MS
    finally:
        engine.dispose()
    assert path.exists()
    # WAL is a property of the file: a plain connection sees it too.
    with sqlite3.connect(path) as plain:
        assert plain.execute("PRAGMA journal_mode").fetchone() == ("wal",)
    plain.close()


def test_migrations_leave_sqlite_foreign_keys_on(tmp_path: Path) -> None:
    url = sqlite_url(tmp_path / "phrilab.db")
    migrate.upgrade(url)
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall() == []
    finally:
        engine.dispose()


@pytest.mark.parametrize(
    ("given", "expected"),
    [
        ("postgresql://u:p%40ss@h:5/d", "postgresql+psycopg://u:p%40ss@h:5/d"),
        ("postgres://u@h/d", "postgresql+psycopg://u@h/d"),
        ("postgresql+psycopg2://u@h/d", "postgresql+psycopg://u@h/d"),
        ("sqlite:///x.db", "sqlite:///x.db"),
    ],
)
def test_urls_are_normalised_to_psycopg3(given: str, expected: str) -> None:
    assert normalise_url(given).render_as_string(hide_password=False) == expected


def test_unsupported_databases_are_refused() -> None:
    with pytest.raises(InputError, match="unsupported database 'mysql'"):
        make_engine("mysql://u@h/d")
    with pytest.raises(InputError, match="not a database URL"):
        make_engine("not a url")


# ---------------------------------------------------------------------------- constraints


def test_duplicate_participant_code_is_rejected(dbsession: Session) -> None:
    dbsession.add(Participant(code="P01"))
    dbsession.commit()
    dbsession.add(Participant(code="P01"))
    with pytest.raises(IntegrityError):
        dbsession.commit()


def test_slot_attempt_is_unique_and_redo_is_a_new_attempt(dbsession: Session) -> None:
    session = new_session(Participant(code="P01"), new_protocol())
    first = new_trial(session, slot=0, attempt=1)
    first.invalid, first.invalid_reason = True, "participant let go"
    redo = new_trial(session, slot=0, attempt=2)
    dbsession.add_all([first, redo])
    dbsession.commit()
    assert [(t.slot, t.attempt) for t in session.trials] == [(0, 1), (0, 2)]
    dbsession.add(new_trial(session, slot=0, attempt=2))
    with pytest.raises(IntegrityError):
        dbsession.commit()


@pytest.mark.parametrize(
    "statement",
    [
        "UPDATE trials SET status = 'exploded'",
        "UPDATE trials SET attempt = 0",
        "UPDATE trials SET target_depth_m = -0.001",
        "UPDATE trials SET invalid = true, invalid_reason = NULL",
        "UPDATE protocols SET repetitions = 0",
        "UPDATE protocols SET order_policy = 'whatever'",
        "UPDATE participants SET age = 0",
        "UPDATE participants SET code = ''",
        "UPDATE sessions SET participant_id = 999",
    ],
)
def test_check_and_foreign_key_constraints_hold(dbsession: Session, statement: str) -> None:
    dbsession.add(new_trial(new_session(Participant(code="P01"), new_protocol())))
    dbsession.commit()
    with pytest.raises(IntegrityError):
        dbsession.execute(text(statement))
        dbsession.commit()
    dbsession.rollback()


def test_recorded_data_cannot_be_deleted_from_under_its_session(dbsession: Session) -> None:
    participant = Participant(code="P01")
    dbsession.add(new_trial(new_session(participant, new_protocol())))
    dbsession.commit()
    with pytest.raises(IntegrityError):
        dbsession.execute(text("DELETE FROM participants"))
        dbsession.commit()
    dbsession.rollback()
    with pytest.raises(IntegrityError):
        dbsession.execute(text("DELETE FROM sessions"))
        dbsession.commit()


def test_at_most_one_model_is_active(dbsession: Session) -> None:
    a = ClassifierModel.from_bytes("mlp-a", b"weights a", metrics={"accuracy": 0.97})
    b = ClassifierModel.from_bytes("mlp-b", b"weights b")
    dbsession.add_all([a, b])
    dbsession.commit()
    activate_model(dbsession, a.id)
    dbsession.commit()
    activate_model(dbsession, b.id)
    dbsession.commit()
    assert active_model(dbsession) is b
    dbsession.refresh(a)
    assert (a.active, b.active) == (False, True)
    assert b.activated_at is not None and b.activated_at.tzinfo is not None
    # The index, not just the helper, refuses a second active model.
    with pytest.raises(IntegrityError):
        dbsession.execute(text("UPDATE classifier_models SET active = true"))
        dbsession.commit()
    dbsession.rollback()
    with pytest.raises(InputError, match="no classifier model"):
        activate_model(dbsession, 12345)


def test_model_hash_is_unique_and_computed(dbsession: Session) -> None:
    import hashlib

    model = ClassifierModel.from_bytes("m", b"\x00\x01weights")
    assert model.sha256 == hashlib.sha256(b"\x00\x01weights").hexdigest()
    assert model.n_bytes == 9
    dbsession.add(model)
    dbsession.commit()
    dbsession.add(ClassifierModel.from_bytes("same file, other name", b"\x00\x01weights"))
    with pytest.raises(IntegrityError):
        dbsession.commit()
    with pytest.raises(InputError, match="empty"):
        ClassifierModel.from_bytes("m", b"")


def test_locked_protocol_design_cannot_change(dbsession: Session) -> None:
    protocol = new_protocol()
    dbsession.add(protocol)
    dbsession.commit()
    protocol.seed = 4  # not locked yet: fine
    protocol.locked = True
    dbsession.commit()
    protocol.description = "notes may still change"
    dbsession.commit()
    protocol.repetitions = 5
    with pytest.raises(InputError, match="locked.*repetitions"):
        dbsession.commit()
    dbsession.rollback()
    protocol.locked = False
    with pytest.raises(InputError, match="cannot be unlocked"):
        dbsession.commit()
    dbsession.rollback()
    dbsession.expire_all()
    assert (protocol.repetitions, protocol.seed, protocol.locked) == (4, 4, True)


# ---------------------------------------------------------------------------- round trips


def test_json_round_trip(dbsession: Session) -> None:
    details = {"nested": {"list": [1, 2.5, None, True], "unicode": "Kraft \u2264 40 N"}}
    session = new_session(Participant(code="P01"), new_protocol())
    dbsession.add(Event(session=None, kind=EventKind.INFO, details=details))
    dbsession.add(new_trial(session))
    dbsession.commit()
    dbsession.expire_all()
    event = dbsession.scalars(select(Event)).one()
    assert event.details == details
    protocol = dbsession.scalars(select(Protocol)).one()
    assert protocol.conditions == CONDITIONS
    stored = dbsession.scalars(select(StudySession)).one()
    assert stored.order_inputs["policy"] == "shared"
    assert Counter(stored.condition_order) == {"C1": 4, "C2": 4, "C3": 4}
    trial = dbsession.scalars(select(Trial)).one()
    assert trial.condition == protocol.condition(trial.condition_name)


def test_times_are_stored_as_utc_and_read_back_aware(dbsession: Session) -> None:
    cest = timezone(timedelta(hours=2))
    consent = datetime(2026, 5, 4, 14, 30, 15, 123456, tzinfo=cest)
    dbsession.add(Participant(code="P01", consented_at=consent, age=31))
    dbsession.commit()
    dbsession.expire_all()
    participant = dbsession.scalars(select(Participant)).one()
    assert participant.consented_at == consent  # the same instant
    assert participant.consented_at is not None and participant.consented_at.tzinfo == UTC
    assert participant.consented_at.hour == 12
    assert participant.created_at.tzinfo == UTC
    assert abs(participant.created_at - datetime.now(UTC)) < timedelta(minutes=1)
    participant.consented_at = datetime(2026, 5, 4, 14, 30)  # naive: whose clock?
    with pytest.raises(StatementError, match="naive datetime"):
        dbsession.commit()


def test_enums_read_back_as_members(dbsession: Session) -> None:
    session = new_session(Participant(code="P01"), new_protocol(policy=OrderPolicy.BLOCKED))
    dbsession.add(new_trial(session))
    dbsession.commit()
    dbsession.expire_all()
    trial = dbsession.scalars(select(Trial)).one()
    assert trial.status is TrialStatus.PENDING
    assert trial.session.status is SessionStatus.PLANNED
    assert trial.session.protocol.order_policy is OrderPolicy.BLOCKED
    raw = dbsession.execute(text("SELECT order_policy FROM protocols")).scalar()
    assert raw == "blocked"


# ---------------------------------------------------------------------------- helpers


def test_best_label_prefers_newest_manual_then_truth_then_auto(dbsession: Session) -> None:
    session = new_session(Participant(code="P01"), new_protocol())
    t1, t2, t3 = new_trial(session, 0), new_trial(session, 1), new_trial(session, 2)
    dbsession.add_all([t1, t2, t3])
    dbsession.commit()
    t0 = datetime(2026, 1, 1, tzinfo=UTC)

    def label(trial: Trial, subtask: Subtask, source: LabelSource, minute: int, t_s: float) -> None:
        dbsession.add(
            Label(
                trial=trial,
                subtask=subtask,
                source=source,
                onset_t_s=t_s,
                created_at=t0 + timedelta(minutes=minute),
            )
        )

    label(t1, Subtask.DRIVING, LabelSource.AUTO, 0, 1.0)
    label(t1, Subtask.DRIVING, LabelSource.MANUAL, 1, 2.0)
    label(t1, Subtask.DRIVING, LabelSource.MANUAL, 5, 3.0)  # newest manual
    label(t1, Subtask.DRIVING, LabelSource.AUTO, 9, 4.0)  # newer, but auto
    label(t1, Subtask.CONTACT, LabelSource.AUTO, 0, 5.0)
    label(t1, Subtask.CONTACT, LabelSource.TRUTH, 1, 6.0)  # truth beats auto
    label(t1, Subtask.CONTACT, LabelSource.AUTO, 2, 7.0)
    label(t2, Subtask.CONTACT, LabelSource.AUTO, 0, 8.0)
    label(t2, Subtask.CONTACT, LabelSource.AUTO, 3, 9.0)  # newest auto
    dbsession.commit()
    best = best_labels(dbsession, [t1.id, t2.id, t3.id])
    onsets = {
        trial: {subtask.value: lab.onset_t_s for subtask, lab in labels.items()}
        for trial, labels in best.items()
    }
    assert onsets == {
        t1.id: {"driving": 3.0, "contact": 6.0},
        t2.id: {"contact": 9.0},
        t3.id: {},
    }
    assert best_labels(dbsession, []) == {}


def test_label_needs_an_onset(dbsession: Session) -> None:
    trial = new_trial(new_session(Participant(code="P01"), new_protocol()))
    dbsession.add(Label(trial=trial, subtask=Subtask.DRIVING, source=LabelSource.MANUAL))
    with pytest.raises(IntegrityError):
        dbsession.commit()


def test_completed_participants_counts_distinct_completed_real_sessions(
    dbsession: Session,
) -> None:
    protocol, other = new_protocol("a"), new_protocol("b")
    p = [Participant(code=f"P{i}") for i in range(5)]
    done = SessionStatus.COMPLETED
    dbsession.add_all(
        [
            new_session(p[0], protocol, status=done),
            new_session(p[0], protocol, status=done),  # the same participant again
            new_session(p[1], protocol, status=done),
            new_session(p[2], protocol, status=SessionStatus.RUNNING),  # started, not completed
            new_session(p[3], protocol, status=SessionStatus.ABORTED),
            new_session(p[4], protocol, status=done, simulated=True),
            new_session(p[3], other, status=done),
        ]
    )
    dbsession.commit()
    assert completed_participants(dbsession, protocol.id) == 2
    assert completed_participants(dbsession, protocol.id, simulated=True) == 1
    assert completed_participants(dbsession, other.id) == 1


def test_software_version_is_recorded_once(engine: Engine) -> None:
    first = record_software_version(engine)
    assert record_software_version(engine) == first
    with Session(engine) as session:
        row = session.get(SoftwareVersion, first)
        assert row is not None and row.db_revision == migrate.head()
        assert len(session.scalars(select(SoftwareVersion)).all()) == 1


def test_record_software_version_needs_a_schema(db_url: str) -> None:
    engine = make_engine(db_url)
    try:
        with pytest.raises(InputError, match="phrilab db upgrade"):
            record_software_version(engine)
    finally:
        engine.dispose()
