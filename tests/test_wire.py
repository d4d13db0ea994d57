"""Every message on the wire (controller.wire), round-tripped with hypothesis: the command
channel's requests, results and replies, the status document, the UDP robot packets, records
and events; and invalid requests refused with their field named."""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.conditions import RAMPS, Condition, parse_condition
from controller.wire import (
    EVENT_DTYPE,
    EVENT_TEXT_BYTES,
    RECORD_DTYPE,
    TrialPhase,
    decode_text,
    empty_records,
    encode_text,
    layout,
    phase_label,
)
from controller.wire import commands as wc
from controller.wire.faults import Fault, RobotFault, robot_fault_label
from controller.wire.robot_udp import (
    BYE,
    CRC,
    HELLO,
    CommandPacket,
    SessionPacket,
    StatePacket,
    decode,
    packet_error,
)
from controller.wire.status import (
    ChannelStatus,
    ControllerStatus,
    ModelInfo,
    RobotStatus,
    SafetyStatus,
    SensorsStatus,
    TimingStats,
    TrialLogStatus,
)

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- conditions of every schedule kind -------------------------------------------------------

positive = st.floats(min_value=1e-3, max_value=1e4, allow_nan=False, allow_infinity=False)
order = st.floats(min_value=1e-3, max_value=1.0, exclude_min=False)
names = st.text(min_size=1, max_size=12).filter(lambda s: s.strip() != "")


def _table(schedule: str, values: st.SearchStrategy[float]) -> st.SearchStrategy[Any]:
    """A parameter as a condition file may write it for the schedule."""
    if schedule == "fixed":
        return values
    if schedule == "subtask":
        table = st.fixed_dictionaries({"idle": values, "driving": values, "contact": values})
        return values | table
    return values | st.lists(values, min_size=2, max_size=2)


@st.composite
def raw_conditions(draw: st.DrawFn, schedule: str | None = None) -> dict[str, Any]:
    """A valid condition as a file or request spells it: every schedule, controller, ramp
    and a random t_w_s; alpha, t_w_s, ramp and the description sometimes left out."""
    schedule = schedule or draw(st.sampled_from(("fixed", "subtask", "distance")))
    controller = draw(st.sampled_from(("ioac", "foac")))
    raw: dict[str, Any] = {"name": draw(names), "controller": controller, "schedule": schedule}
    raw["m"] = draw(_table(schedule, positive))
    raw["b"] = draw(_table(schedule, positive))
    alphas = st.just(1.0) if controller == "ioac" else order
    if draw(st.booleans()):
        raw["alpha"] = draw(_table(schedule, alphas))
    if draw(st.booleans()):
        raw["t_w_s"] = draw(st.floats(min_value=0.0, max_value=5.0))
    if draw(st.booleans()):
        raw["ramp"] = draw(st.sampled_from(RAMPS))
    if draw(st.booleans()):
        raw["description"] = draw(st.text(max_size=20))
    return raw


conditions = raw_conditions().map(parse_condition)


@FAST
@given(raw_conditions())
def test_a_condition_survives_its_one_serialisation(raw: dict[str, Any]) -> None:
    c = parse_condition(raw)
    assert c.t_w_s == raw.get("t_w_s", 0.2) and c.ramp == raw.get("ramp", "linear")
    snapshot = json.loads(json.dumps(c.to_dict()))
    back = parse_condition(snapshot)
    assert back == c
    assert back.to_dict() == c.to_dict()


@FAST
@given(
    raw_conditions(schedule="distance"),
    st.floats(min_value=0.0, max_value=5.0).filter(lambda t: t != 0.2),
    st.sampled_from(("parabolic", "minimum-jerk")),
)
def test_a_distance_schedule_keeps_its_ramp_time_and_shape(
    raw: dict[str, Any], t_w_s: float, ramp: str
) -> None:
    """The source-fallback ramp of a distance schedule is timed by t_w_s and shaped by ramp:
    both must come back from the snapshot (they used to be dropped for 0.2 s linear)."""
    c = parse_condition({**raw, "t_w_s": t_w_s, "ramp": ramp})
    back = parse_condition(c.to_dict())
    assert (back.t_w_s, back.ramp) == (t_w_s, ramp)


def test_a_condition_is_immutable_and_hashable() -> None:
    c = parse_condition({"name": "X", "controller": "ioac", "m": 10, "b": 100})
    with pytest.raises(AttributeError, match="immutable"):
        c.m = (1.0,)  # type: ignore[misc]
    assert {c: 1}[parse_condition(c.to_dict())] == 1
    assert repr(c).startswith("Condition(name='X'")


# --- command-channel requests ----------------------------------------------------------------

ids = st.integers(min_value=0, max_value=2**53)
reasons = st.text(max_size=wc.REASON_MAX_CHARS)
depths = st.floats(min_value=wc.TARGET_DEPTH_MIN_M, max_value=wc.TARGET_DEPTH_MAX_M)
surfaces = st.floats(min_value=wc.SURFACE_MIN_M, max_value=wc.SURFACE_MAX_M)


@st.composite
def arm_requests(draw: st.DrawFn) -> wc.ArmRequest:
    condition = draw(conditions)
    surface: float | str | None = draw(st.one_of(surfaces, st.just("detect"), st.none()))
    if condition.schedule == "distance":
        surface = draw(surfaces)
    source = draw(st.sampled_from((None, "oracle", "rules", "model")))
    model = draw(st.one_of(st.none(), st.text(min_size=1, max_size=30)))
    if source == "model" and not model:
        model = "models/m.phm"
    return wc.ArmRequest(
        id=draw(ids),
        trial_id=draw(st.integers(min_value=1, max_value=2**53)),
        condition=condition,
        target_depth_m=draw(depths),
        surface_x_m=surface,
        source=source,
        model=model,
    )


requests = st.one_of(
    st.builds(wc.PingRequest, id=ids),
    st.builds(wc.StatusRequest, id=ids),
    arm_requests(),
    st.builds(wc.AbortRequest, id=ids, reason=reasons),
    st.builds(wc.EndRequest, id=ids),
    st.builds(wc.EstopRequest, id=ids, reason=reasons),
    st.builds(wc.ResetRequest, id=ids),
    st.builds(wc.TareRequest, id=ids),
    st.builds(wc.LoadModelRequest, id=ids, path=st.text(max_size=40)),
    st.builds(wc.ShutdownRequest, id=ids),
)


def test_every_command_type_is_generated_here() -> None:
    assert set(wc.COMMAND_TYPES) == {
        str(t.__struct_config__.tag) for t in typing.get_args(wc.Command)
    }
    assert set(wc.RESULTS) == set(wc.COMMAND_TYPES)


@FAST
@given(requests)
def test_every_request_round_trips_in_its_json_shape(req: wc.Command) -> None:
    line = wc.encode(req)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    raw = json.loads(line)
    assert raw["type"] == req.__struct_config__.tag and raw["id"] == req.id
    assert wc.decode_command(line) == req
    assert wc.parse_command(raw) == req
    if isinstance(req, wc.ArmRequest):  # the condition travels as its snapshot
        assert raw["condition"] == req.condition.to_dict()


# --- results and replies ---------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)
counts = st.integers(min_value=0, max_value=2**53)
models = st.builds(ModelInfo, path=st.text(max_size=30), sha256=st.text("0123456789abcdef"))
timing = st.builds(
    TimingStats,
    rate_hz=st.sampled_from((500.0, 1000.0)),
    cycles=counts,
    compute_p50_us=finite,
    compute_p99_us=finite,
    compute_max_us=finite,
    lateness_p50_us=finite,
    lateness_p99_us=finite,
    lateness_max_us=finite,
    missed=counts,
    missed_fraction=st.floats(0.0, 1.0),
    total_cycles=counts,
)
maybe = st.one_of(st.none(), finite)
statuses = st.builds(
    ControllerStatus,
    state=st.sampled_from(("running", "estop", "faulted")),
    version=st.text(max_size=10),
    rate_hz=st.sampled_from((500.0, 1000.0)),
    cycle=counts,
    t_s=finite,
    phase=st.sampled_from([p.label for p in TrialPhase]),
    trial_id=counts,
    condition=names,
    condition_snapshot=conditions,
    source=st.sampled_from(wc.SOURCES),
    model=st.one_of(st.none(), models),
    label=st.integers(-1, 2),
    depth_m=maybe,
    target_depth_m=depths,
    safety=st.builds(
        SafetyStatus,
        latched=st.integers(0, 2**32 - 1),
        flags=st.lists(st.text(max_size=8)),
        reason=st.text(max_size=20),
    ),
    robot=st.builds(
        RobotStatus,
        driver=st.sampled_from(("sim", "udp://10.0.0.5:7600")),
        fault=st.text(max_size=20),
        x_m=maybe,
        v_mps=maybe,
        f_int_n=maybe,
        f_h_n=maybe,
        link=st.one_of(st.none(), st.dictionaries(st.text(max_size=8), counts, max_size=4)),
    ),
    sensors=st.builds(SensorsStatus, driver=st.just("sim"), bias_n=st.tuples(finite, finite)),
    loop=timing,
    os=st.dictionaries(
        st.text(max_size=8),
        st.one_of(st.text(max_size=8), st.integers(-5, 5), finite, st.booleans()),
        max_size=4,
    ),
    channel=st.builds(ChannelStatus, connected=st.integers(0, 8)),
    trial_log=st.builds(TrialLogStatus, files=counts, error=st.text(max_size=20)),
)
results: dict[str, st.SearchStrategy[msgspec.Struct]] = {
    "ping": st.builds(wc.PingResult, t_s=finite, cycle=counts, version=st.text(max_size=8)),
    "status": statuses,
    "arm": st.builds(wc.TrialResult, trial_id=counts),
    "abort": st.builds(wc.TrialResult, trial_id=counts),
    "end": st.builds(wc.TrialResult, trial_id=counts),
    "estop": st.builds(wc.EmptyResult),
    "reset": st.builds(wc.EmptyResult),
    "tare": st.builds(wc.TareResult, bias_n=st.tuples(finite, finite)),
    "load_model": models,
    "shutdown": st.builds(wc.EmptyResult),
}


@FAST
@given(st.sampled_from(sorted(results)).flatmap(lambda k: st.tuples(st.just(k), results[k])))
def test_every_result_round_trips_through_an_ok_reply(case: tuple[str, msgspec.Struct]) -> None:
    kind, result = case
    line = wc.encode(wc.OkReply(id=7, result=result))
    raw = json.loads(line)
    assert list(raw) == ["id", "ok", "result"] and raw["ok"] is True
    reply = wc.decode_as(line, wc.Reply)
    assert reply.ok and reply.id == 7 and reply.code is None
    assert wc.decode_as(reply.result, wc.RESULTS[kind]) == result


@FAST
@given(statuses)
def test_the_status_document_keeps_its_keys(status: ControllerStatus) -> None:
    doc = json.loads(wc.ENCODER.encode(status))
    assert set(doc) == {f.name for f in msgspec.structs.fields(ControllerStatus)}
    assert set(doc["robot"]) == {"driver", "fault", "x_m", "v_mps", "f_int_n", "f_h_n", "link"}
    assert doc["condition_snapshot"] == status.condition_snapshot.to_dict()
    assert wc.decode_as(json.dumps(doc).encode(), ControllerStatus) == status


def test_non_finite_measurements_are_null_in_the_status() -> None:
    robot = RobotStatus("sim", "", math.nan, None, math.inf, -math.inf, None)
    assert json.loads(wc.ENCODER.encode(robot))["x_m"] is None


@FAST
@given(ids | st.none(), st.sampled_from(list(wc.ErrorCode)), st.text(max_size=50))
def test_an_error_reply_carries_its_code_and_the_client_raises_its_class(
    rid: int | None, code: wc.ErrorCode, text: str
) -> None:
    line = wc.encode(wc.ErrorReply(id=rid, error=text, code=code))
    raw = json.loads(line)
    assert raw == {"id": rid, "ok": False, "error": text, "code": code.value}
    reply = wc.decode_as(line, wc.Reply)
    err = wc.command_error(reply.code, reply.error)
    assert str(err) == text and isinstance(err, wc.ChannelError)
    expected = wc.COMMAND_ERRORS.get(code, wc.CommandError)
    assert type(err) is expected and (code not in wc.COMMAND_ERRORS or err.code == code)


@FAST
@given(st.text("0123456789abcdef", min_size=2, max_size=64), st.booleans())
def test_the_handshake_messages_round_trip(nonce: str, ok: bool) -> None:
    hello = wc.Challenge(nonce=nonce, version=1, channel=wc.CHANNEL_VERSION)
    assert wc.decode_as(wc.encode(hello), wc.Challenge) == hello
    assert json.loads(wc.encode(hello))["type"] == "challenge"
    answer = wc.AuthAnswer(hmac=nonce)
    assert wc.decode_as(wc.encode(answer), wc.AuthAnswer) == answer
    auth = wc.AuthReply(ok=ok)
    assert wc.decode_as(wc.encode(auth), wc.AuthReply) == auth
    # A controller before channel version 2 sent no "channel": it reads as 1, refused.
    old = wc.decode_as(b'{"type": "challenge", "nonce": "00", "version": 1}', wc.Challenge)
    assert old.channel == 1 != wc.CHANNEL_VERSION


# --- invalid requests are refused, naming the field --------------------------------------------


def _floats(**bounds: float) -> st.SearchStrategy[float]:
    return st.floats(allow_nan=False, allow_infinity=False, **bounds)  # type: ignore[arg-type]


wrong_values: dict[str, st.SearchStrategy[Any]] = {
    "id": st.one_of(st.integers(max_value=-1), st.text(), st.booleans(), _floats()),
    "trial_id": st.one_of(st.integers(max_value=0), st.text(), st.booleans(), _floats()),
    "target_depth_m": st.one_of(
        _floats(max_value=wc.TARGET_DEPTH_MIN_M, exclude_max=True),
        _floats(min_value=wc.TARGET_DEPTH_MAX_M, exclude_min=True),
        st.text(),
        st.booleans(),
        st.none(),
    ),
    "surface_x_m": st.one_of(
        _floats(min_value=wc.SURFACE_MAX_M, exclude_min=True),
        st.text().filter(lambda s: s != "detect"),
        st.booleans(),
    ),
    "source": st.one_of(st.text().filter(lambda s: s not in wc.SOURCES), st.integers()),
    "model": st.one_of(st.integers(), st.booleans(), st.lists(st.integers(), max_size=2)),
}


@FAST
@given(arm_requests(), st.sampled_from(sorted(wrong_values)), st.data())
def test_an_arm_with_one_bad_field_is_refused_naming_it(
    req: wc.ArmRequest, name: str, data: st.DataObject
) -> None:
    raw = json.loads(wc.encode(req))
    raw[name] = data.draw(wrong_values[name])
    line = json.dumps(raw).encode()
    with pytest.raises(wc.CommandInvalid) as info:
        wc.decode_command(line)
    assert str(info.value).startswith(f"arm command: {name}")
    rid = raw["id"]  # echoed in the error reply when it is an integer at all
    readable = isinstance(rid, int) and not isinstance(rid, bool)
    assert info.value.code is wc.ErrorCode.INVALID
    assert info.value.request_id == (rid if readable else None)


@FAST
@given(requests, st.text(min_size=1, max_size=10).filter(lambda s: s not in ("id", "type")))
def test_an_unknown_field_is_refused(req: wc.Command, field: str) -> None:
    raw = json.loads(wc.encode(req))
    if field in raw:
        return
    raw[field] = 1
    with pytest.raises(wc.CommandInvalid) as info:
        wc.decode_command(json.dumps(raw).encode())
    kind = req.__struct_config__.tag
    assert str(info.value) == f"{kind} command: unknown field {field!r}"


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (b"{not json", "malformed JSON"),
        (b"[1, 2]", "a command must be a JSON object"),
        (b'{"id": 1}', "a command needs a type"),
        (b'{"id": 1, "type": "fly"}', "unknown command type 'fly'"),
        (b'{"id": -1, "type": "ping"}', "ping command: id must be an integer >= 0"),
        (b'{"id": 1, "type": "estop", "reason": 5}', "estop command: reason must be a string"),
        (b'{"id": 1, "type": "load_model"}', "load_model command: path is required"),
        (b'{"id": 1, "type": "arm", "trial_id": 1}', "arm command: condition is required"),
    ],
)
def test_malformed_requests_are_named(line: bytes, message: str) -> None:
    with pytest.raises(wc.CommandInvalid) as info:
        wc.decode_command(line)
    assert str(info.value).startswith(message)


def test_arm_rules_across_fields() -> None:
    base = {"id": 3, "type": "arm", "trial_id": 9, "target_depth_m": 0.005}
    c1 = parse_condition({"name": "C", "controller": "ioac", "m": 1, "b": 2}).to_dict()
    t2 = {"name": "T", "controller": "foac", "schedule": "distance", "m": 1, "b": [2, 3]}
    for extra, message in (
        ({"condition": c1, "source": "model"}, "source 'model' needs a model file"),
        ({"condition": t2}, "a distance schedule needs a calibrated surface_x_m"),
        ({"condition": {**c1, "alpha": 0.5}}, "an ioac condition needs alpha = 1"),
        ({"condition": c1, "source": "fly"}, "source: invalid enum value 'fly' (one of"),
    ):
        with pytest.raises(wc.CommandInvalid) as info:
            wc.decode_command(json.dumps({**base, **extra}).encode())
        assert message in str(info.value) and info.value.request_id == 3
    arm = wc.decode_command(json.dumps({**base, "condition": c1, "model": "m.phm"}).encode())
    assert isinstance(arm, wc.ArmRequest)
    assert arm.resolved_source == "model" and arm.surface_m is None
    assert isinstance(arm.condition, Condition)


# --- the UDP robot packets -------------------------------------------------------------------

u32 = st.integers(0, 2**32 - 1)
anyfloat = st.floats(allow_nan=True, allow_infinity=True)
state_packets = st.builds(
    StatePacket,
    seq=u32,
    ack_seq=u32,
    period_us=u32,
    fault=st.sampled_from([int(f) for f in RobotFault]),
    status=st.integers(0, 2**16 - 1),
    truth=st.integers(-1, 2),
    t_s=anyfloat,
    x_m=anyfloat,
    v_mps=anyfloat,
    f_int_n=anyfloat,
    f_h_n=anyfloat,
    surface_x_m=anyfloat,
    v_cmd_mps=anyfloat,
)
command_packets = st.builds(
    CommandPacket,
    seq=u32,
    ack_seq=u32,
    v_ref_mps=anyfloat,
    phase=st.sampled_from([int(p) for p in TrialPhase]),
    flags=st.integers(0, 2**16 - 1),
)
session_packets = st.builds(
    SessionPacket, kind=st.sampled_from((HELLO, BYE)), seq=u32, period_us=u32
)
packets = st.one_of(state_packets, command_packets, session_packets)


@FAST
@given(packets)
def test_every_packet_round_trips_bit_for_bit(packet: StatePacket) -> None:
    data = packet.pack()
    assert packet_error(data) is None
    back = decode(data)
    assert type(back) is type(packet) and back.pack() == data  # NaN included
    if all(math.isfinite(v) for v in dataclasses.astuple(back) if isinstance(v, float)):
        assert back == packet


@FAST
@given(packets, st.data())
def test_any_changed_byte_is_refused(packet: StatePacket, data: st.DataObject) -> None:
    raw = bytearray(packet.pack())
    i = data.draw(st.integers(0, len(raw) - 1))
    raw[i] ^= data.draw(st.integers(1, 255))
    reason = packet_error(raw)
    assert reason is not None
    if i >= 4:  # past magic, version and type: only the checksum can tell
        assert reason == "bad_checksum"
    assert packet_error(bytes(raw[: -CRC.size - 1])) is not None  # truncated


# --- records, events, phases and faults ------------------------------------------------------


@FAST
@given(st.binary(min_size=RECORD_DTYPE.itemsize * 3, max_size=RECORD_DTYPE.itemsize * 3))
def test_records_round_trip_through_their_stored_layout(raw: bytes) -> None:
    rec = np.frombuffer(raw, dtype=RECORD_DTYPE)
    stored = json.loads(json.dumps(layout(RECORD_DTYPE)))  # what a header keeps
    rebuilt = np.dtype(
        {
            "names": [n for n, _, _ in stored],
            "formats": [t for _, t, _ in stored],
            "offsets": [o for _, _, o in stored],
            "itemsize": RECORD_DTYPE.itemsize,
        }
    )
    assert rebuilt == RECORD_DTYPE
    assert np.frombuffer(rec.tobytes(), dtype=rebuilt).tobytes() == raw


@FAST
@given(st.text(st.characters(blacklist_characters="\0"), max_size=120))
def test_event_text_round_trips_cut_on_a_character_boundary(text: str) -> None:
    ev = np.zeros(1, dtype=EVENT_DTYPE)
    ev["text"] = encode_text(text)
    back = decode_text(ev["text"][0])
    text = text.encode("utf-8", errors="replace").decode()  # lone surrogates become "?"
    size = len(text.encode())
    if size <= EVENT_TEXT_BYTES:
        assert back == text
    else:  # cut to fit, never inside a character (a UTF-8 character is at most 4 bytes)
        assert text.startswith(back) and EVENT_TEXT_BYTES - 4 < len(back.encode()) <= 96


def test_event_text_with_a_lone_surrogate_is_written_not_raised() -> None:
    assert decode_text(encode_text("bad \ud800 reason")) == "bad ? reason"


def test_empty_records_mark_labels_unknown() -> None:
    rec = empty_records(2)
    assert rec.dtype == RECORD_DTYPE and (rec["label"] == -1).all() and (rec["truth"] == -1).all()


def test_phases_by_label_and_running() -> None:
    for p in TrialPhase:
        assert TrialPhase.from_label(p.label) is p and phase_label(int(p)) == p.label
    assert phase_label(99) is None
    running = {p for p in TrialPhase if p.running}
    assert running == {p for p in TrialPhase if TrialPhase.HOMING <= p <= TrialPhase.RETRACTED}
    with pytest.raises(ValueError, match="unknown trial phase"):
        TrialPhase.from_label("drilling")


def test_fault_words() -> None:
    assert robot_fault_label(1) == "command timeout" and robot_fault_label(2) == "e-stop"
    assert robot_fault_label(77) == "code 77"
    assert Fault.ROBOT_STATE_LOST.describe("gone").startswith("robot state stopped arriving")
    assert Fault.ROBOT_STATE_LOST.clears_with_robot and not Fault.FORCE_SENSOR.clears_with_robot
