"""The HTTP API's pydantic models, by role (the ORM classes live in server.models):

    ParticipantCreate  (request body, POST)      ParticipantUpdate (PATCH, every field optional)
    ParticipantPublic  (one, in responses)       ParticipantsPublic(data, count)

and the same pattern for protocols, sessions and trials, plus the bodies of the trial and
controller actions, and a protocol's Results (ResultsPublic). Units are in the field names
(`target_depth_m`, `surface_x_m`); every time is timezone-aware UTC. Condition snapshots are
the canonical dicts of `controller.conditions.Condition.to_dict()`.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from enum import StrEnum
from typing import Annotated, Any, Literal

from annotated_types import Ge, Le
from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    SerializerFunctionWrapHandler,
    Strict,
    StringConstraints,
    Tag,
    model_serializer,
)

from server.models import Handedness, RequeueRule, SessionStatus, Sex, Subtask, TrialStatus
from server.orders import MAX_SEED, OrderPolicy

INT64_MAX = 2**63 - 1
"""The largest integer the database holds (ids, offsets): larger ones are 422, never sent."""
Id = Annotated[int, Ge(1), Le(INT64_MAX)]
"""A database id."""

ParticipantCode = Annotated[
    str,
    StringConstraints(
        strip_whitespace=True, min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_.-]+$"
    ),
]
"""A pseudonymous code: ASCII letters, digits, `_`, `.` and `-` (never a name)."""

CONSENT_EARLIEST = datetime(2000, 1, 1, tzinfo=UTC)
"""The earliest consent date accepted."""
CONSENT_AHEAD = timedelta(days=1)
"""A consent date may lie at most this far in the future (clocks that disagree)."""


def plausible_consent(value: datetime) -> datetime:
    """A consent time from CONSENT_EARLIEST to now + CONSENT_AHEAD, as UTC (ValueError else,
    also for a time that UTC cannot hold, such as 9999-12-31T23:59:59-14:00)."""
    try:
        utc = value.astimezone(UTC)
    except (OverflowError, ValueError):
        raise ValueError("is outside the range of dates that can be stored") from None
    latest = datetime.now(UTC) + CONSENT_AHEAD
    if not CONSENT_EARLIEST <= utc <= latest:
        raise ValueError(
            f"must lie between {CONSENT_EARLIEST:%Y-%m-%d} and tomorrow "
            f"({latest:%Y-%m-%d}), got {utc:%Y-%m-%dT%H:%M:%SZ}"
        )
    return utc


ConsentTime = Annotated[
    AwareDatetime,
    AfterValidator(plausible_consent),
    Field(description="ISO 8601 with a UTC offset, from 2000-01-01 to tomorrow"),
]
"""When informed consent was given (a plausible date: CONSENT_EARLIEST .. now + 1 day)."""


def _not_bool(value: Any) -> Any:
    if isinstance(value, bool):
        raise ValueError("must be an integer number of years, not a boolean")
    return value


Age = Annotated[
    int, BeforeValidator(_not_bool), Field(gt=0, lt=150, description="years (never a boolean)")
]

Reason = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=200)]
Notes = Annotated[str, StringConstraints(max_length=10_000)]
TargetDepth = Annotated[float, Field(ge=0.0005, le=0.05, description="m (paper: 0.005)")]
SurfaceX = Annotated[float, Field(ge=-1.0, le=2.0, description="calibrated surface X, m")]


class _Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt field is an error, not ignored


class Message(BaseModel):
    """Every error response: `detail` says what is wrong (validation errors add `errors`)."""

    detail: str
    errors: list[dict[str, Any]] | None = None


# ---------------------------------------------------------------------------- participants


class ParticipantCreate(_Body):
    code: ParticipantCode
    age: Age | None = None
    sex: Sex | None = None
    handedness: Handedness | None = None
    notes: Notes | None = None
    consented_at: ConsentTime | None = None
    """When informed consent was given; a session cannot start before it is set."""


class ParticipantUpdate(_Body):
    code: ParticipantCode | None = None
    age: Age | None = None
    sex: Sex | None = None
    handedness: Handedness | None = None
    notes: Notes | None = None
    consented_at: ConsentTime | None = None


class ParticipantPublic(_Public):
    id: int
    code: str
    age: int | None
    sex: Sex | None
    handedness: Handedness | None
    notes: str | None
    consented_at: datetime | None
    created_at: datetime


class ParticipantsPublic(BaseModel):
    data: list[ParticipantPublic]
    count: int


# ---------------------------------------------------------------------------- conditions


Number = Annotated[float, Strict()]
"""A JSON number (an integer too; never a string or a boolean)."""
ParameterIn = Number | dict[str, Any] | list[Any]
"""A parameter as a condition file spells it: a number, an {idle, driving, contact} table
(subtask schedule) or an [at start, at contact] pair (distance schedule). Its values (m, b >
0; 0 < alpha <= 1, and 1 for ioac) are checked by controller.conditions.parse_condition,
whose errors name the field (`condition 'x'.b.driving: expected a number`)."""
Controller = Literal["ioac", "foac"]
"""Integer- or fractional-order admittance controller (controller.conditions.CONTROLLERS)."""
Schedule = Literal["fixed", "subtask", "distance"]
"""How m, b and alpha change during a trial (controller.conditions.SCHEDULES)."""
Ramp = Literal["linear", "parabolic", "minimum-jerk"]
"""Shape of a parameter change over t_w (controller.conditions.RAMPS)."""


class ConditionSpec(_Body):
    """An inline admittance condition (docs/conditions.md); a field left out takes the
    condition file's default."""

    name: Annotated[str, StringConstraints(min_length=1)]
    description: str | None = None
    controller: Controller
    schedule: Schedule | None = None
    """Default `fixed`."""
    m: ParameterIn
    """Virtual mass, kg s^(alpha-1)."""
    b: ParameterIn
    """Damping, N s/m."""
    alpha: ParameterIn | None = None
    """Fractional order, default 1."""
    t_w_s: Number | None = None
    """Ramp time of a parameter change, s (default 0.2)."""
    ramp: Ramp | None = None
    """Default `linear`."""

    def fields(self) -> dict[str, Any]:
        """The fields as given (what controller.conditions.parse_condition reads); a null is
        a field left out (its default)."""
        return self.model_dump(exclude_unset=True, exclude_none=True)


def _condition_kind(value: Any) -> str:
    return "name" if isinstance(value, str) else "inline"


ConditionRef = Annotated[
    Annotated[str, Tag("name")] | Annotated[ConditionSpec, Tag("inline")],
    Discriminator(_condition_kind),
]
"""A library condition's name ("C2") or a full inline condition."""


class SubtaskValues(BaseModel):
    """One value per processed subtask."""

    idle: float
    driving: float
    contact: float


Parameter = float | SubtaskValues | tuple[float, float]
"""A fixed value, a value per subtask, or an [at start, at contact] pair."""


class ConditionSnapshot(BaseModel):
    """A condition with every parameter spelled out (`Condition.to_dict()`: what a protocol
    stores and the controller is armed with)."""

    name: str
    controller: Controller
    schedule: Schedule
    m: Parameter
    """Virtual mass, kg s^(alpha-1)."""
    b: Parameter
    """Damping, N s/m."""
    alpha: Parameter
    t_w_s: float | None = None
    """Ramp time of a parameter change, s (subtask schedules)."""
    ramp: Ramp | None = None
    """Subtask schedules."""
    description: str | None = None

    @model_serializer(mode="wrap")
    def _as_stored(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data: dict[str, Any] = handler(self)
        for key in ("t_w_s", "ramp", "description"):  # present only where the snapshot has them
            if data.get(key) is None:
                data.pop(key, None)
        return data


class ConditionsPublic(BaseModel):
    """The condition library: canonical snapshots (every parameter spelled out)."""

    data: list[ConditionSnapshot]
    count: int


# ---------------------------------------------------------------------------- protocols


class ProtocolCreate(_Body):
    name: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=128)]
    description: Notes | None = None
    conditions: Annotated[list[ConditionRef], Field(min_length=1, max_length=32)]
    """Each a library condition's name ("C2") or a full inline condition (validated)."""
    repetitions: Annotated[int, Field(ge=1, le=100)] = 4
    order_policy: OrderPolicy = OrderPolicy.SHARED
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] | None = None
    """Seed of the order's shuffle; None draws one (it is stored either way)."""
    target_depth_m: TargetDepth = 0.005
    requeue: RequeueRule = RequeueRule.NEXT
    """Where a slot without a valid attempt (aborted, faulted, ended before the target,
    marked invalid) runs again: `next` (default: right away, the drawn order otherwise kept)
    or `end` (after every slot not yet run)."""


class ProtocolUpdate(_Body):
    """Name and description can always change; the design fields only until a session uses
    the protocol (then it is locked: 409)."""

    name: (
        Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=128)]
        | None
    ) = None
    description: Notes | None = None
    conditions: Annotated[list[ConditionRef], Field(min_length=1, max_length=32)] | None = None
    repetitions: Annotated[int, Field(ge=1, le=100)] | None = None
    order_policy: OrderPolicy | None = None
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] | None = None
    target_depth_m: TargetDepth | None = None
    requeue: RequeueRule | None = None


class ProtocolPublic(_Public):
    id: int
    name: str
    description: str | None
    conditions: list[dict[str, Any]]
    """The stored snapshots (ConditionSnapshot's fields; kept as stored)."""
    repetitions: int
    order_policy: OrderPolicy
    seed: int
    target_depth_m: float
    requeue: RequeueRule
    """Where a slot without a valid attempt runs again (`next` or `end`)."""
    locked: bool
    created_at: datetime
    n_slots: int
    """Trials per session: conditions x repetitions."""


class ProtocolsPublic(BaseModel):
    data: list[ProtocolPublic]
    count: int


class OrderPreview(BaseModel):
    """The order a session of this protocol would get now (nothing is stored)."""

    protocol_id: int
    participant_code: str | None
    conditions_by_slot: list[str]
    provenance: dict[str, Any]


# ---------------------------------------------------------------------------- trials


class TrialPublic(_Public):
    id: int
    session_id: int
    slot: int
    attempt: int
    latest: bool
    """Whether this is the newest attempt of its slot (only that one can be armed or redone)."""
    condition_name: str
    condition: dict[str, Any]
    status: TrialStatus
    started_at: datetime | None
    """When the recording began (the arm)."""
    ended_at: datetime | None
    surface_x_m: float | None
    target_depth_m: float
    notes: str | None
    invalid: bool
    invalid_reason: str | None
    n_samples: int
    n_gaps: int
    simulated: bool
    controller_trial_id: int | None
    model_id: int | None
    model_sha256: str | None
    subtask_source: str | None = None
    """What drove the adaptation: `oracle` (simulation ground truth), `rules` or
    `model NAME sha256:HASH12`; None before the arm."""
    run_index: int | None = None
    """Order in which the session's attempts were armed (1 = first)."""
    max_depth_m: float | None = None
    """Deepest depth the controller measured, m (once finished)."""
    incomplete_reason: str | None = None
    """Why the finished trial did not reach the target (aborted, faulted, ended early)."""
    created_at: datetime


class TrialsPublic(BaseModel):
    data: list[TrialPublic]
    count: int


class LabelPublic(_Public):
    id: int
    subtask: str
    onset_t_s: float | None
    onset_seq: int | None
    source: str
    author: str | None
    note: str | None
    created_at: datetime


class GapPublic(_Public):
    first_seq: int
    last_seq: int
    n_missing: int
    reason: str


class TrialDetail(TrialPublic):
    labels: list[LabelPublic]
    gaps: list[GapPublic]
    first_seq: int | None
    last_seq: int | None


class TrialArm(_Body):
    source: Literal["oracle", "rules", "model"] | None = None
    """Subtask source; default: `model` with the registered model named (or the registry's
    active model), else `oracle` (the sim's ground truth)."""
    model_id: Id | None = None
    """A registered classifier model (`/api/models`) to run instead of the active one."""
    model: Annotated[str, StringConstraints(max_length=300)] | None = None
    """Older clients: a registered model's id, SHA-256, `<sha256>.phm` or name (never a path
    the server would read: refused)."""
    surface_x_m: SurfaceX | None = None
    """Calibrated workpiece surface, m; None lets the controller detect it at Contact."""


class TrialAbort(_Body):
    reason: Reason = "operator"


class TrialRedo(_Body):
    reason: Reason | None = None
    mark_invalid: bool = True
    """Mark the attempt being redone invalid (reason: `redone: <reason>`) unless it already is."""


class TrialInvalidate(_Body):
    reason: Reason


class TrialUpdate(_Body):
    notes: Notes | None = None
    invalid: bool | None = None
    invalid_reason: Reason | None = None


class LabelCreate(_Body):
    """A researcher's onset of one subtask, on the trial's controller clock."""

    subtask: Subtask
    onset_t_s: Annotated[float, Field(allow_inf_nan=False, description="s (records' t_s)")]
    author: Annotated[str, StringConstraints(strip_whitespace=True, max_length=128)] | None = None
    """Who set it (initials); default `operator`."""
    note: Annotated[str, StringConstraints(max_length=2000)] | None = None


class TrialLabels(BaseModel):
    trial_id: int
    t_first_s: float | None
    """Time of the trial's first and last stored record, s (None without samples)."""
    t_last_s: float | None
    labels: list[LabelPublic]
    """Every label of the trial, oldest first."""
    best: dict[str, LabelPublic]
    """The label that counts for each subtask that has one (`driving`, `contact`)."""


class AutoLabels(BaseModel):
    trial_id: int
    suggested: dict[str, float | None]
    """The suggested onsets, s: `driving`, `contact` (None where none was found)."""
    created: list[LabelPublic]
    replaced: int
    """Earlier auto labels of the trial removed."""
    labels: TrialLabels


class TrialMetricsPublic(BaseModel):
    trial_id: int
    metrics: dict[str, float]
    """`analysis.metrics.TrialMetrics.to_dict()`: keys carry their units."""
    units: dict[str, str]
    onsets: dict[str, float]
    """`driving`, `contact` (the best labels) and `target` (RETRACT appeared), s."""
    sources: dict[str, str]
    """Source of the Driving and Contact onsets used (manual, truth or auto)."""
    label_ids: dict[str, int]
    n_samples: int
    """Records analysed (the trial's start up to the target)."""
    complete: bool = True
    """Whether the trial completed and reached the target; False: the metrics describe an
    incomplete trial (`incomplete_reason`) and analysis excludes it."""
    incomplete_reason: str | None = None
    excluded_reason: str | None = None
    """Why analysis (analysis.trials) leaves the trial out; None when it counts."""


class SamplesPublic(BaseModel):
    """Columns of a trial's stored records (decimated to at most `max_points`)."""

    trial_id: int
    n_samples: int
    stride: int
    columns: dict[str, list[float | int | None]]


class EventPublic(_Public):
    id: int
    trial_id: int | None
    session_id: int | None
    seq: int | None
    t_s: float | None
    wall_time: datetime
    kind: str
    code: int | None
    value: float | None
    text: str | None
    details: dict[str, Any] | None


class EventsPublic(BaseModel):
    data: list[EventPublic]
    count: int


# ---------------------------------------------------------------------------- sessions


class SessionCreate(_Body):
    participant_id: Id | None = None
    participant_code: ParticipantCode | None = None
    """Either the participant's id or code."""
    protocol_id: Id
    notes: Notes | None = None
    simulated: bool | None = None
    """Simulated participant; default: whether the station's robot is the simulation."""


class SessionUpdate(_Body):
    notes: Notes | None = None


class SessionAbort(_Body):
    reason: Reason = "operator"


class SessionPublic(_Public):
    id: int
    participant_id: int
    participant_code: str
    protocol_id: int
    protocol_name: str
    condition_order: list[str]
    order_seed: int
    order_inputs: dict[str, Any]
    status: SessionStatus
    simulated: bool
    current_slot: int
    """First slot without a completed, valid attempt (= n_slots when all are done)."""
    n_slots: int
    n_completed: int
    """Slots whose newest attempt completed and is valid."""
    next_trial_id: int | None
    """The pending newest attempt of the first slot that has one: what the console arms."""
    active_trial_id: int | None
    """The attempt armed or running now, if any."""
    missing_slots: list[int] = []
    """Slots (0-based) without a completed, valid attempt that reached the target."""
    next_slot: int | None = None
    """Slot (0-based) of `next_trial_id`: the header, the runner and the dialogs name it."""
    station: str | None
    notes: str | None
    created_at: datetime
    started_at: datetime | None
    ended_at: datetime | None


class SessionsPublic(BaseModel):
    data: list[SessionPublic]
    count: int


class SessionDetail(SessionPublic):
    trials: list[TrialPublic]


# ---------------------------------------------------------------------------- models


class ModelHeader(BaseModel):
    """What the model file says of itself (controller.mlp: its header, as the controller
    reads it)."""

    model: str
    sha256: str
    window: int
    """Samples per classifier window."""
    rate_hz: float
    """Loop rate the model was trained for, Hz."""
    fingerprint: str | None
    """Training-data fingerprint."""
    classes: Any
    features: Any
    training: Any
    created: Any
    software_version: Any


class ModelPublic(BaseModel):
    """A registered classifier model (without its bytes: GET /api/models/{id}/file)."""

    id: int
    name: str
    sha256: str
    """SHA-256 of the file, hex."""
    n_bytes: int
    active: bool
    """The model new trials are armed with (at most one)."""
    created_at: datetime
    activated_at: datetime | None
    metrics: dict[str, Any] | None
    """Validation metrics from the file's header."""
    evaluation: dict[str, Any] | None = None
    """The activation gate's evaluation on held-out recordings (server.model_gate)."""
    activation_reason: str | None = None
    """Why it was activated below the gate's floor, when it was."""
    training_fingerprint: str | None
    notes: str | None
    header: ModelHeader


class ModelActivate(_Body):
    """Activating a model: below the gate's floor (or with no held-out recording to evaluate
    on) it needs the operator's reason, which is recorded with the model."""

    reason: Reason | None = None


class ModelsPublic(BaseModel):
    data: list[ModelPublic]
    count: int
    active_id: int | None


class ActiveModel(BaseModel):
    active_id: int | None
    """The active model's id (None: trials use the simulation's truth or the rules)."""


# ---------------------------------------------------------------------------- controller


class HealthPublic(BaseModel):
    """A liveness probe's answer (no token needed)."""

    status: Literal["ok"]
    version: str
    controller: str
    """The supervisor's state (`disabled` without a managed controller)."""
    recorder_attached: bool


class EstopBody(_Body):
    reason: Reason = "operator"


class ControllerPublic(BaseModel):
    """Everything the console shows about the station's controller."""

    supervisor: dict[str, Any]
    """Process state: `state` (disabled, starting, running, restarting, stopping, stopped,
    failed, external), pid, restarts, last exit, log file."""
    config: dict[str, Any] | None = None
    """The configuration the controller is started with (DATA/controller.json, every field of
    controller.config.ControllerConfig: robot, rate_hz, sim, limits, trial, loop, ...); null
    when this server manages no controller."""
    reachable: bool
    """The stream is attached and its writer is alive."""
    status: dict[str, Any] | None
    """The controller's own status document (phase, trial, safety, loop statistics, ...)."""
    live: dict[str, Any]
    """The newest record and stream counters, as the recorder sees them."""
    recorder: dict[str, Any]
    prompt: dict[str, Any]
    """The prompt page's current screen, clients and measured latency."""
    lsl: dict[str, Any] | None = None
    """The Lab Streaming Layer outlets (docs/lsl.md): samples and markers pushed, whether an
    inlet is connected, source ids; null when they are off."""


class CommandResult(BaseModel):
    command: str
    result: dict[str, Any]


# ---------------------------------------------------------------------------- results


class ResultsState(StrEnum):
    """Where a protocol's Results stand (GET /api/protocols/{id}/results `state`)."""

    EMPTY = "empty"
    """No session of the protocol yet: nothing to analyse."""
    COMPUTING = "computing"
    """The analysis of the data as they are now runs (a thread of the server)."""
    WAITING = "waiting"
    """The data changed but the analysis waits: a trial runs on the station, or another
    protocol's analysis is computing."""
    READY = "ready"
    """`analysis` is of the data as they are now."""
    FAILED = "failed"
    """The analysis of the data as they are now failed: `error` says why."""


class MetricPublic(BaseModel):
    """A metric of the trial table (analysis.metrics), as the Results page shows it."""

    key: str
    label: str
    """The paper's symbol and subtask for its four metrics, else the key."""
    unit: str
    """SI unit of the values in this response."""
    display_unit: str
    display_scale: float
    """Multiply by this to show the value in display_unit (velocities in mm/s)."""
    meaning: str
    paper: bool
    """One of the paper's four performance metrics (its Fig. perfmetrics, in its order)."""


class SessionProgressPublic(BaseModel):
    session: int
    participant: str
    status: str | None
    slots: int
    valid_slots: int
    """Slots with an attempt that counts."""
    attempts: int


class ConditionSummaryPublic(BaseModel):
    """A condition and metric: the population mean over participants' means and its 95 % t
    interval (SI unit of the metric; null where it does not exist)."""

    condition: str
    metric: str
    unit: str
    n_participants: int
    mean: float | None
    sd: float | None
    ci_low: float | None
    ci_high: float | None
    relative_change_vs_reference: float | None


class AnovaPublic(BaseModel):
    """One-way repeated-measures ANOVA of a metric over the complete participants."""

    metric: str
    n_participants: int
    f: float | None
    df1: float
    df2: float
    p: float | None
    eps_gg: float | None
    p_gg: float | None
    eps_hf: float | None
    p_hf: float | None
    partial_eta_squared: float | None


class PairwisePublic(BaseModel):
    """A paired t-test between two conditions, Bonferroni-adjusted, with Cohen's d_z."""

    metric: str
    a: str
    b: str
    n_participants: int
    mean_difference: float | None
    t: float | None
    df: int
    p: float | None
    p_bonferroni: float | None
    dz: float | None
    significant: bool
    """p_bonferroni below the paper's threshold (`significance_p`)."""


class ExcludedPublic(BaseModel):
    """An attempt that does not count, and why (analysis.trials)."""

    participant: str
    session: int
    condition: str
    slot: int
    """1-based."""
    attempt: int
    reason: str | None


class FigurePublic(BaseModel):
    name: str
    title: str
    caption: str
    png_url: str
    svg_url: str


class AnalysisPublic(BaseModel):
    """What `phrilab analyze` computes for the protocol (analysis.analyze.StudyAnalysis)."""

    created_utc: str
    software_version: str
    """phrilab version of the analysis."""
    data_software_versions: list[str]
    """phrilab versions that recorded the data."""
    order_policy: str
    seed: int | None
    conditions: list[str]
    """In protocol order."""
    reference: str
    """The condition effects are relative to (C1, else the first condition)."""
    significance_p: float
    metrics: list[MetricPublic]
    n_attempts: int
    n_valid: int
    sessions: list[SessionProgressPublic]
    n_sessions_completed: int
    order_balance: dict[str, dict[str, int]]
    """Slot (1-based) -> condition -> sessions that ran it there: the order policy's
    balance."""
    condition_summary: list[ConditionSummaryPublic]
    anova: list[AnovaPublic]
    pairwise: list[PairwisePublic]
    anova_participants: list[str]
    dropped: dict[str, list[str]]
    """Participants left out of the ANOVA -> the conditions they lack a valid trial in."""
    notes: list[str]
    excluded: list[ExcludedPublic]
    figures: list[FigurePublic]
    document: dict[str, Any]
    """The `phrilab analyze --json` document."""


class ComputingPublic(BaseModel):
    started_at: datetime
    done: int
    """Trials evaluated so far (then the figures are drawn)."""
    total: int


class ResultsPublic(BaseModel):
    """A protocol's Results: the newest analysis, and whether it is of the data as they
    are now (`revision`)."""

    protocol_id: int
    protocol_name: str
    state: ResultsState
    detail: str
    """The state in words."""
    revision: str
    """Fingerprint of the data the analysis reads, as they are now."""
    computed_revision: str | None
    stale: bool
    """`analysis` is of older data (a newer one is computing, waiting or failed)."""
    computed_at: datetime | None
    compute_s: float | None
    """How long the analysis took, s (wall clock)."""
    computing: ComputingPublic | None
    error: str | None
    analysis: AnalysisPublic | None
