"""The trial database: SQLAlchemy 2.0 ORM classes (schemas for the API live elsewhere).

    participants ─< sessions >─ protocols
                      │
                      └─< trials ─< sample_chunks, sample_gaps, labels
    events (per trial or per session)   classifier_models   software_versions

Conventions: every timestamp is timezone-aware UTC (`UTCDateTime` refuses naive values);
enumerations are short strings with CHECK constraints (portable, no native enum types to
migrate); JSON is the generic type (TEXT on SQLite, json on PostgreSQL), and a JSON value is
changed by assigning a new one (in-place edits of a loaded list or dict are not tracked). Data is
protected: deleting a participant, protocol, session or model that data refers to fails
(RESTRICT); only a trial's own samples, gaps and labels go with it (CASCADE).
Changes to this module need an Alembic revision: see docs/database.md.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Dialect,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    event,
    func,
    inspect,
    select,
    text,
    update,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, relationship

from controller import wire
from controller.errors import InputError
from server.orders import OrderPolicy

NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}
"""Constraint names are predictable, so later migrations (and SQLite batch mode) can name them."""


def utc_now() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A point in time, stored as UTC; always read back timezone-aware (UTC).

    SQLite has no time zones, so values are stored as naive UTC there; naive inputs are refused
    everywhere (their meaning depends on the machine that wrote them).
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError(f"naive datetime {value!r}: give a timezone-aware time")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _enum(cls: type[StrEnum], name: str) -> Enum:
    """A string column restricted to the values of `cls` by a CHECK constraint named `name`."""
    return Enum(
        cls,
        name=name,
        native_enum=False,
        create_constraint=True,
        length=32,
        values_callable=lambda members: [m.value for m in members],
        validate_strings=True,
    )


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime}


# ---------------------------------------------------------------------------- enumerations


class Sex(StrEnum):
    FEMALE = "female"
    MALE = "male"
    DIVERSE = "diverse"
    UNDISCLOSED = "undisclosed"


class Handedness(StrEnum):
    LEFT = "left"
    RIGHT = "right"
    AMBIDEXTROUS = "ambidextrous"


class SessionStatus(StrEnum):
    PLANNED = "planned"
    RUNNING = "running"
    PAUSED = "paused"
    COMPLETED = "completed"
    ABORTED = "aborted"


class TrialStatus(StrEnum):
    PENDING = "pending"
    ARMED = "armed"
    RUNNING = "running"
    COMPLETED = "completed"
    ABORTED = "aborted"
    FAULTED = "faulted"

    @property
    def finished(self) -> bool:
        return self in (TrialStatus.COMPLETED, TrialStatus.ABORTED, TrialStatus.FAULTED)


ACTIVE_SESSION = (SessionStatus.RUNNING, SessionStatus.PAUSED)
"""A session under way on its station (at most one per station)."""
UNFINISHED_TRIAL = (TrialStatus.ARMED, TrialStatus.RUNNING)
"""A trial the controller has been given and not finished (at most one per station)."""


class RequeueRule(StrEnum):
    """Where a protocol runs a slot again that has no valid attempt (aborted, faulted, ended
    before the target, marked invalid)."""

    NEXT = "next"  # the new attempt is the next trial armed
    END = "end"  # ... after every slot not yet run, in the order they were re-queued


class Subtask(StrEnum):
    """Subtasks whose onset a label marks (Idle is what precedes Driving)."""

    DRIVING = "driving"
    CONTACT = "contact"


class LabelSource(StrEnum):
    TRUTH = "truth"  # simulation ground truth
    AUTO = "auto"  # suggested by an algorithm
    MANUAL = "manual"  # set by a researcher


LABEL_PRIORITY = (LabelSource.MANUAL, LabelSource.TRUTH, LabelSource.AUTO)
"""Which source wins when several label the same subtask; within a source the newest wins."""


class EventKind(StrEnum):
    """Kinds of stored events (the controller's `wire.EventKind` maps onto these)."""

    PROMPT = "prompt"  # what the participant's page showed
    PHASE = "phase"  # trial phase change (code: wire.TrialPhase)
    SAFETY = "safety"  # safety flags raised (code: wire.SafetyFlag bits)
    OPERATOR = "operator"  # an operator's command (arm, abort, redo, estop, ...)
    LABEL = "label"  # processed subtask label changed (code: controller.subtask)
    FAULT = "fault"  # something failed
    INFO = "info"  # anything else worth keeping


EVENT_KIND_FROM_WIRE: dict[wire.EventKind, EventKind] = {
    wire.EventKind.PHASE: EventKind.PHASE,
    wire.EventKind.LABEL: EventKind.LABEL,
    wire.EventKind.SAFETY: EventKind.SAFETY,
    wire.EventKind.COMMAND: EventKind.OPERATOR,
    wire.EventKind.FAULT: EventKind.FAULT,
    wire.EventKind.INFO: EventKind.INFO,
}


# ---------------------------------------------------------------------------- entities


class SoftwareVersion(Base):
    """Which software wrote data: phrilab version, wire schema, database revision."""

    __tablename__ = "software_versions"
    __table_args__ = (UniqueConstraint("version", "wire_schema_version", "db_revision"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    version: Mapped[str] = mapped_column(String(64))
    wire_schema_version: Mapped[int] = mapped_column(Integer)
    """`controller.wire.SCHEMA_VERSION`: the layout of sample records in `sample_chunks`."""
    db_revision: Mapped[str] = mapped_column(String(64))
    """Alembic revision of the database when this version first wrote to it."""
    first_seen_at: Mapped[datetime] = mapped_column(default=utc_now)


class Participant(Base):
    """A pseudonymous participant: a code, optional demographics, never a name."""

    __tablename__ = "participants"
    __table_args__ = (
        CheckConstraint("length(code) > 0", name="code_not_empty"),
        CheckConstraint("age IS NULL OR (age > 0 AND age < 150)", name="age_range"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    code: Mapped[str] = mapped_column(String(32), unique=True)
    age: Mapped[int | None] = mapped_column(Integer)
    """Years."""
    sex: Mapped[Sex | None] = mapped_column(_enum(Sex, "sex"))
    handedness: Mapped[Handedness | None] = mapped_column(_enum(Handedness, "handedness"))
    notes: Mapped[str | None] = mapped_column(Text)
    consented_at: Mapped[datetime | None] = mapped_column()
    """When informed consent was given; None until then (no session may start)."""
    created_at: Mapped[datetime] = mapped_column(default=utc_now)

    sessions: Mapped[list[StudySession]] = relationship(back_populates="participant")


class Protocol(Base):
    """A study design: the conditions, how often and in which order they run.

    `conditions` holds full snapshots (dicts with at least a unique "name"), so later edits to a
    condition library never change what a protocol meant. Once a session uses the protocol it
    is `locked`: its design fields can no longer change (checked on flush).
    """

    __tablename__ = "protocols"
    __table_args__ = (
        CheckConstraint("length(name) > 0", name="name_not_empty"),
        CheckConstraint("repetitions > 0", name="repetitions_positive"),
        CheckConstraint("seed >= 0", name="seed_non_negative"),
        CheckConstraint("target_depth_m > 0", name="target_depth_positive"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    description: Mapped[str | None] = mapped_column(Text)
    conditions: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    repetitions: Mapped[int] = mapped_column(Integer)
    order_policy: Mapped[OrderPolicy] = mapped_column(_enum(OrderPolicy, "order_policy"))
    seed: Mapped[int] = mapped_column(BigInteger)
    target_depth_m: Mapped[float] = mapped_column(Float, default=0.005)
    """Drill depth at which RETRACT appears, m (paper: 5 mm)."""
    locked: Mapped[bool] = mapped_column(Boolean, default=False)
    requeue: Mapped[RequeueRule] = mapped_column(
        _enum(RequeueRule, "requeue"), default=RequeueRule.NEXT, server_default="next"
    )
    """Where a slot left without a valid attempt runs again: `next` (right away) or `end`
    (after every slot not yet run)."""
    created_at: Mapped[datetime] = mapped_column(default=utc_now)

    sessions: Mapped[list[StudySession]] = relationship(back_populates="protocol")

    @property
    def condition_names(self) -> list[str]:
        """Names of the conditions, in protocol order. Raises InputError if a snapshot has none."""
        names = []
        for i, condition in enumerate(self.conditions):
            name = condition.get("name") if isinstance(condition, dict) else None
            if not isinstance(name, str) or not name:
                raise InputError(f"protocol {self.name!r}: condition {i} has no name")
            names.append(name)
        return names

    def condition(self, name: str) -> dict[str, Any]:
        """The snapshot of condition `name`. Raises InputError if the protocol has no such one."""
        for condition in self.conditions:
            if condition.get("name") == name:
                return condition
        raise InputError(f"protocol {self.name!r} has no condition {name!r}")


PROTOCOL_DESIGN_FIELDS = (
    "conditions",
    "repetitions",
    "order_policy",
    "seed",
    "target_depth_m",
    "requeue",
)


@event.listens_for(Protocol, "before_update")
def _refuse_locked_protocol_change(_mapper: Any, connection: Any, protocol: Protocol) -> None:
    # The stored flag, not the in-memory one: an expired or half-edited object cannot cheat.
    was_locked = connection.scalar(select(Protocol.locked).where(Protocol.id == protocol.id))
    if not was_locked:
        return
    if not protocol.locked:
        raise InputError(f"protocol {protocol.name!r} is locked: it cannot be unlocked")
    state = inspect(protocol)
    changed = [f for f in PROTOCOL_DESIGN_FIELDS if state.attrs[f].history.has_changes()]
    if changed:
        raise InputError(
            f"protocol {protocol.name!r} is locked (sessions use it): "
            f"cannot change {', '.join(changed)}; create a new protocol instead"
        )


class StudySession(Base):
    """One participant's run through a protocol, with the trial order generated for it."""

    __tablename__ = "sessions"
    __table_args__ = (
        CheckConstraint("current_slot >= 0", name="current_slot_non_negative"),
        Index(None, "protocol_id", "status"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="RESTRICT"), index=True
    )
    protocol_id: Mapped[int] = mapped_column(ForeignKey("protocols.id", ondelete="RESTRICT"))
    condition_order: Mapped[list[str]] = mapped_column(JSON)
    """Condition name of each slot (slot 0 first): `orders.TrialOrder.conditions_by_slot`."""
    order_seed: Mapped[int] = mapped_column(BigInteger)
    """Seed the order's shuffle used (`TrialOrder.rng_seed`)."""
    order_inputs: Mapped[dict[str, Any]] = mapped_column(JSON)
    """What produced the order: `TrialOrder.provenance()` (policy, seed, row, counts)."""
    status: Mapped[SessionStatus] = mapped_column(
        _enum(SessionStatus, "status"), default=SessionStatus.PLANNED
    )
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)
    current_slot: Mapped[int] = mapped_column(Integer, default=0)
    """Slot the session is at (0-based); equals len(condition_order) once all are done."""
    station: Mapped[str | None] = mapped_column(String(128))
    """Which station ran it (host name), when several share one database."""
    notes: Mapped[str | None] = mapped_column(Text)
    software_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("software_versions.id", ondelete="RESTRICT")
    )
    created_at: Mapped[datetime] = mapped_column(default=utc_now)
    started_at: Mapped[datetime | None] = mapped_column()
    ended_at: Mapped[datetime | None] = mapped_column()

    participant: Mapped[Participant] = relationship(back_populates="sessions")
    protocol: Mapped[Protocol] = relationship(back_populates="sessions")
    trials: Mapped[list[Trial]] = relationship(
        back_populates="session", order_by="[Trial.slot, Trial.attempt]"
    )
    software_version: Mapped[SoftwareVersion | None] = relationship()


class Trial(Base):
    """One attempt at one slot of a session. A redo is a new attempt in the same slot; the
    old attempt is kept (and usually marked invalid)."""

    __tablename__ = "trials"
    __table_args__ = (
        UniqueConstraint("session_id", "slot", "attempt"),
        CheckConstraint("slot >= 0", name="slot_non_negative"),
        CheckConstraint("attempt >= 1", name="attempt_positive"),
        CheckConstraint("target_depth_m > 0", name="target_depth_positive"),
        CheckConstraint("n_samples >= 0", name="n_samples_non_negative"),
        CheckConstraint("n_gaps >= 0", name="n_gaps_non_negative"),
        CheckConstraint("NOT invalid OR invalid_reason IS NOT NULL", name="invalid_has_reason"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id", ondelete="RESTRICT"))
    slot: Mapped[int] = mapped_column(Integer)
    attempt: Mapped[int] = mapped_column(Integer, default=1)
    condition_name: Mapped[str] = mapped_column(String(128))
    condition: Mapped[dict[str, Any]] = mapped_column(JSON)
    """Full snapshot of the condition this trial ran (as in the protocol)."""
    status: Mapped[TrialStatus] = mapped_column(
        _enum(TrialStatus, "status"), default=TrialStatus.PENDING
    )
    started_at: Mapped[datetime | None] = mapped_column()
    ended_at: Mapped[datetime | None] = mapped_column()
    model_id: Mapped[int | None] = mapped_column(
        ForeignKey("classifier_models.id", ondelete="RESTRICT")
    )
    model_sha256: Mapped[str | None] = mapped_column(String(64))
    """SHA-256 of the classifier model the controller ran (hex)."""
    surface_x_m: Mapped[float | None] = mapped_column(Float)
    """Position X of the workpiece surface, m (robot frame): the registered one given at arm,
    else where the controller's contact criterion found it (tool-side force); None before."""
    target_depth_m: Mapped[float] = mapped_column(Float)
    """Depth at which RETRACT appears, m."""
    subtask_source: Mapped[str | None] = mapped_column(String(200))
    """What drove the adaptation: `oracle` (simulation ground truth), `rules`, or
    `model NAME sha256:HASH12` (set at arm)."""
    run_index: Mapped[int | None] = mapped_column(Integer)
    """Order in which the session's attempts were armed (1 = first); None until armed."""
    max_depth_m: Mapped[float | None] = mapped_column(Float)
    """Deepest depth the controller measured in the trial, m (set when it finished)."""
    incomplete_reason: Mapped[str | None] = mapped_column(Text)
    """Why a finished trial did not reach the target (aborted, faulted, ended early); None
    when it did, or before it finished."""
    notes: Mapped[str | None] = mapped_column(Text)
    invalid: Mapped[bool] = mapped_column(Boolean, default=False)
    invalid_reason: Mapped[str | None] = mapped_column(Text)
    n_samples: Mapped[int] = mapped_column(Integer, default=0)
    """Records stored in `sample_chunks` (kept by `server.samples`)."""
    n_gaps: Mapped[int] = mapped_column(Integer, default=0)
    """Rows in `sample_gaps`: seq ranges the recorder could not fill."""
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)
    controller_trial_id: Mapped[int | None] = mapped_column(BigInteger)
    """`trial_id` the controller wrote into this trial's records."""
    software_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("software_versions.id", ondelete="RESTRICT")
    )
    created_at: Mapped[datetime] = mapped_column(default=utc_now)

    session: Mapped[StudySession] = relationship(back_populates="trials")
    model: Mapped[ClassifierModel | None] = relationship()
    labels: Mapped[list[Label]] = relationship(
        back_populates="trial", cascade="all, delete-orphan", passive_deletes=True
    )
    software_version: Mapped[SoftwareVersion | None] = relationship()


class SampleChunk(Base):
    """A run of consecutive loop records of one trial, stored as one blob.

    `data` is `server.samples.encode_chunk` output: a small header, then `n_records` records
    of `controller.wire.RECORD_DTYPE` (little-endian), possibly zlib-compressed. Seqs inside a
    chunk increase strictly; chunks of a trial follow each other (chunk_index order = seq order).
    """

    __tablename__ = "sample_chunks"
    __table_args__ = (
        UniqueConstraint("trial_id", "chunk_index"),
        CheckConstraint("chunk_index >= 0", name="chunk_index_non_negative"),
        CheckConstraint("n_records > 0", name="n_records_positive"),
        CheckConstraint("first_seq >= 0 AND last_seq >= first_seq", name="seq_range"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"))
    chunk_index: Mapped[int] = mapped_column(Integer)
    first_seq: Mapped[int] = mapped_column(BigInteger)
    last_seq: Mapped[int] = mapped_column(BigInteger)
    n_records: Mapped[int] = mapped_column(Integer)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class SampleGap(Base):
    """Loop cycles first_seq..last_seq (inclusive) of a trial that were not recorded."""

    __tablename__ = "sample_gaps"
    __table_args__ = (
        CheckConstraint("first_seq >= 0 AND last_seq >= first_seq", name="seq_range"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"), index=True)
    first_seq: Mapped[int] = mapped_column(BigInteger)
    last_seq: Mapped[int] = mapped_column(BigInteger)
    reason: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)

    @property
    def n_missing(self) -> int:
        return self.last_seq - self.first_seq + 1


class Label(Base):
    """Onset of a subtask in a trial, from one source. Sources coexist; `best_labels` picks."""

    __tablename__ = "labels"
    __table_args__ = (
        CheckConstraint("onset_t_s IS NOT NULL OR onset_seq IS NOT NULL", name="onset_given"),
        CheckConstraint("onset_seq IS NULL OR onset_seq >= 0", name="onset_seq_non_negative"),
        Index(None, "trial_id", "subtask"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"))
    subtask: Mapped[Subtask] = mapped_column(_enum(Subtask, "subtask"))
    onset_t_s: Mapped[float | None] = mapped_column(Float)
    """Onset on the controller clock, s (the records' `t_s`)."""
    onset_seq: Mapped[int | None] = mapped_column(BigInteger)
    """Onset as the loop cycle (the records' `seq`)."""
    source: Mapped[LabelSource] = mapped_column(_enum(LabelSource, "source"))
    author: Mapped[str | None] = mapped_column(String(128))
    """Who set it: a researcher's initials, or the algorithm and its version."""
    note: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)

    trial: Mapped[Trial] = relationship(back_populates="labels")


class Event(Base):
    """Something that happened during a session or trial, on both clocks when known."""

    __tablename__ = "events"
    __table_args__ = (
        Index(None, "trial_id", "seq"),
        Index(None, "session_id", "wall_time"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id", ondelete="RESTRICT"))
    session_id: Mapped[int | None] = mapped_column(ForeignKey("sessions.id", ondelete="RESTRICT"))
    seq: Mapped[int | None] = mapped_column(BigInteger)
    """Loop cycle at which it happened (controller events)."""
    t_s: Mapped[float | None] = mapped_column(Float)
    """Controller clock, s."""
    wall_time: Mapped[datetime] = mapped_column(default=utc_now)
    kind: Mapped[EventKind] = mapped_column(_enum(EventKind, "kind"))
    code: Mapped[int | None] = mapped_column(Integer)
    """Kind-specific code (new TrialPhase, SafetyFlag bits, label code, ...)."""
    value: Mapped[float | None] = mapped_column(Float)
    """Kind-specific number (depth at RETRACT, force at a limit, ...)."""
    text: Mapped[str | None] = mapped_column(Text)
    details: Mapped[dict[str, Any] | None] = mapped_column(JSON)

    trial: Mapped[Trial | None] = relationship()
    session: Mapped[StudySession | None] = relationship()


class ClassifierModel(Base):
    """A trained subtask classifier in the registry. At most one is `active` (the one new
    trials use): a partial unique index enforces it, `activate_model` switches safely."""

    __tablename__ = "classifier_models"
    __table_args__ = (
        CheckConstraint("length(sha256) = 64", name="sha256_length"),
        CheckConstraint("n_bytes > 0", name="n_bytes_positive"),
        Index(
            "uq_classifier_models_one_active",
            "active",
            unique=True,
            sqlite_where=text("active"),
            postgresql_where=text("active"),
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128))
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    """SHA-256 of `data`, hex."""
    data: Mapped[bytes] = mapped_column(LargeBinary)
    """The model file's bytes."""
    n_bytes: Mapped[int] = mapped_column(Integer)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    """Validation metrics (accuracy, weighted F1, confusion matrix, detection delays)."""
    training_fingerprint: Mapped[str | None] = mapped_column(String(128))
    """Hash identifying the training data (which trials and labels)."""
    notes: Mapped[str | None] = mapped_column(Text)
    active: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)
    activated_at: Mapped[datetime | None] = mapped_column()
    evaluation: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    """The activation gate's evaluation on held-out recordings (server.model_gate): per-class
    accuracy, detection delays, false transitions, the floor and the verdict."""
    activation_reason: Mapped[str | None] = mapped_column(Text)
    """Why the operator activated it below the floor (None: it passed, or never activated)."""

    @classmethod
    def from_bytes(
        cls,
        name: str,
        data: bytes,
        *,
        metrics: dict[str, Any] | None = None,
        training_fingerprint: str | None = None,
        notes: str | None = None,
    ) -> ClassifierModel:
        """A registry entry for a model file, its hash and size computed from `data`."""
        if not data:
            raise InputError(f"model {name!r}: the model file is empty")
        return cls(
            name=name,
            sha256=hashlib.sha256(data).hexdigest(),
            data=data,
            n_bytes=len(data),
            metrics=metrics,
            training_fingerprint=training_fingerprint,
            notes=notes,
        )


# ---------------------------------------------------------------------------- helpers


def activate_model(session: Session, model_id: int) -> ClassifierModel:
    """Make `model_id` the one active model (others are deactivated first, in the same
    transaction, so the one-active index never sees two). Raises InputError if unknown."""
    model = session.get(ClassifierModel, model_id)
    if model is None:
        raise InputError(f"no classifier model with id {model_id}")
    session.flush()
    session.execute(
        update(ClassifierModel)
        .where(ClassifierModel.active, ClassifierModel.id != model_id)
        .values(active=False)
        .execution_options(synchronize_session="fetch")
    )
    if not model.active:
        session.execute(
            update(ClassifierModel)
            .where(ClassifierModel.id == model_id)
            .values(active=True, activated_at=utc_now())
            .execution_options(synchronize_session="fetch")
        )
    return model


def active_model(session: Session) -> ClassifierModel | None:
    return session.scalar(select(ClassifierModel).where(ClassifierModel.active))


def best_labels(session: Session, trial_ids: Iterable[int]) -> dict[int, dict[Subtask, Label]]:
    """The label that counts for each (trial, subtask): the newest label of the first source
    in `LABEL_PRIORITY` (manual, then truth, then auto) that has one. Trials without labels
    map to an empty dict."""
    ids = sorted(set(trial_ids))
    best: dict[int, dict[Subtask, Label]] = {i: {} for i in ids}
    if not ids:
        return best
    rank = {source: i for i, source in enumerate(LABEL_PRIORITY)}
    # Oldest first, so a later label of an equal-or-better source replaces an earlier one.
    rows = session.scalars(
        select(Label).where(Label.trial_id.in_(ids)).order_by(Label.created_at, Label.id)
    )
    for label in rows:
        chosen = best[label.trial_id]
        held = chosen.get(label.subtask)
        if held is None or rank[label.source] <= rank[held.source]:
            chosen[label.subtask] = label
    return best


def completed_participants(session: Session, protocol_id: int, *, simulated: bool = False) -> int:
    """How many distinct participants completed a session of this protocol (the row counter
    of the latin-square order). Simulated and real sessions are counted apart."""
    query = select(func.count(func.distinct(StudySession.participant_id))).where(
        StudySession.protocol_id == protocol_id,
        StudySession.status == SessionStatus.COMPLETED,
        StudySession.simulated == simulated,
    )
    return int(session.scalar(query) or 0)
