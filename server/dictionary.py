"""The export's data dictionary: the unit and meaning of every column of every exported table.

    from server.dictionary import describe, dictionary_rows
    describe("samples", "f_h_n")     # ("N", "human force F_h at the handle sensor")
    dictionary_rows(["trials", "samples"])   # (table, column, unit, meaning) rows

Written into every export (dictionary.csv, a `dictionary` table in SQLite) and, for Parquet, as
each field's metadata (`unit`, `meaning`). Units are SI; "" where a column has none (ids, text),
"UTC" for times. tests/test_export.py checks that every exported column is described here.
"""

from __future__ import annotations

from typing import Final

from analysis.trials import TRIAL_COLUMNS

_ID: Final = ("", "row id (primary key)")
_CREATED: Final = ("UTC", "when the row was created")

ENTITIES: Final[dict[str, dict[str, tuple[str, str]]]] = {
    "software_versions": {
        "id": _ID,
        "version": ("", "phrilab version that wrote data"),
        "wire_schema_version": ("", "controller.wire.SCHEMA_VERSION: the sample record layout"),
        "db_revision": ("", "Alembic revision of the database when this version first wrote"),
        "first_seen_at": ("UTC", "when this version first wrote to the database"),
    },
    "participants": {
        "id": _ID,
        "code": ("", "pseudonymous participant code (simulated ones start SIM-)"),
        "age": ("years", "age"),
        "sex": ("", "female, male, diverse or undisclosed"),
        "handedness": ("", "left, right or ambidextrous"),
        "notes": ("", "free text (simulated: JSON of the participant model)"),
        "consented_at": ("UTC", "when informed consent was given; empty until then"),
        "created_at": _CREATED,
    },
    "protocols": {
        "id": _ID,
        "name": ("", "protocol name"),
        "description": ("", "free text"),
        "conditions": ("", "JSON list of the condition snapshots, in protocol order"),
        "repetitions": ("", "repetitions of each condition per session"),
        "order_policy": (
            "",
            "how each session's trial order is made (shared, per-participant, ...)",
        ),
        "seed": ("", "seed of the order policy"),
        "target_depth_m": ("m", "drill depth at which RETRACT appears"),
        "locked": ("", "sessions use it, so its design can no longer change"),
        "requeue": ("", "where a slot without a valid attempt runs again: next or end"),
        "created_at": _CREATED,
    },
    "models": {
        "id": _ID,
        "name": ("", "classifier model name"),
        "sha256": ("", "SHA-256 of the model file (hex)"),
        "n_bytes": ("bytes", "size of the model file"),
        "metrics": ("", "JSON of the validation metrics (accuracy, F1, confusion, delays)"),
        "training_fingerprint": ("", "hash identifying the training data"),
        "notes": ("", "free text"),
        "active": ("", "the model new trials use"),
        "created_at": _CREATED,
        "activated_at": ("UTC", "when it was last made active"),
        "evaluation": ("", "JSON: the model gate's evaluation on held-out recordings"),
        "activation_reason": ("", "why it was activated below the gate's floor"),
    },
    "sessions": {
        "id": _ID,
        "participant_id": ("", "participants.id"),
        "protocol_id": ("", "protocols.id"),
        "condition_order": ("", "JSON list: the condition of each slot, slot 0 first"),
        "order_seed": ("", "seed the order's shuffle used"),
        "order_inputs": ("", "JSON: what produced the order (policy, seed, row, counts)"),
        "status": ("", "planned, running, paused, completed or aborted"),
        "simulated": ("", "a simulated session (phrilab import)"),
        "current_slot": ("", "slot the session is at, 0-based"),
        "station": ("", "host name of the station that ran it"),
        "notes": ("", "free text"),
        "software_version_id": ("", "software_versions.id"),
        "created_at": _CREATED,
        "started_at": ("UTC", "when the session started"),
        "ended_at": ("UTC", "when the session ended"),
    },
    "trials": {
        "id": _ID,
        "session_id": ("", "sessions.id"),
        "participant_id": ("", "participants.id (from the session)"),
        "slot": ("", "position in the session's order, 0-based (trial_table.slot is 1-based)"),
        "attempt": ("", "attempt at this slot, 1-based (a redo is a new attempt)"),
        "condition_name": ("", "condition this attempt ran"),
        "condition": ("", "JSON snapshot of that condition (m, b, alpha per subtask, ...)"),
        "status": ("", "pending, armed, running, completed, aborted or faulted"),
        "started_at": ("UTC", "when the attempt was armed"),
        "ended_at": ("UTC", "when it ended"),
        "model_id": ("", "models.id of the classifier in the loop"),
        "model_sha256": ("", "SHA-256 of the classifier model in the loop"),
        "surface_x_m": ("m", "workpiece surface position X (robot frame): registered, or found"),
        "subtask_source": (
            "",
            "oracle (simulation ground truth), rules, or model NAME sha256:HASH",
        ),
        "run_index": ("", "order in which the session's attempts were armed (1 = first)"),
        "max_depth_m": ("m", "deepest drill depth measured in the trial"),
        "incomplete_reason": ("", "why it did not reach the target (aborted, faulted, early)"),
        "target_depth_m": ("m", "drill depth at which RETRACT appears"),
        "notes": ("", "free text (simulated: JSON of the simulation inputs)"),
        "invalid": ("", "marked invalid by the operator"),
        "invalid_reason": ("", "why it was marked invalid"),
        "n_samples": ("", "records stored"),
        "n_gaps": ("", "ranges of loop cycles the recorder could not store"),
        "simulated": ("", "a simulated trial"),
        "controller_trial_id": ("", "trial id the controller wrote into the records"),
        "software_version_id": ("", "software_versions.id"),
        "created_at": _CREATED,
    },
    "labels": {
        "id": _ID,
        "trial_id": ("", "trials.id"),
        "subtask": ("", "whose onset: driving or contact"),
        "onset_t_s": ("s", "onset on the controller clock (samples.t_s)"),
        "onset_seq": ("", "onset as the loop cycle (samples.seq)"),
        "source": ("", "truth (simulation), auto (suggested) or manual (a researcher)"),
        "author": ("", "who or what set it"),
        "note": ("", "free text"),
        "created_at": _CREATED,
        "best": ("", "the label that counts: manual > truth > auto, newest within a source"),
    },
    "sample_gaps": {
        "id": _ID,
        "trial_id": ("", "trials.id"),
        "first_seq": ("", "first missing loop cycle"),
        "last_seq": ("", "last missing loop cycle (inclusive)"),
        "reason": ("", "why they are missing"),
        "created_at": _CREATED,
    },
    "events": {
        "id": _ID,
        "trial_id": ("", "trials.id, when the event belongs to a trial"),
        "session_id": ("", "sessions.id, when it belongs to a session"),
        "seq": ("", "loop cycle at which it happened (controller events)"),
        "t_s": ("s", "controller clock"),
        "wall_time": ("UTC", "wall-clock time"),
        "kind": ("", "prompt, phase, safety, operator, label, fault or info"),
        "code": ("", "kind-specific code (phases.code, safety_flags bits, subtasks.code)"),
        "value": ("", "kind-specific number (depth at RETRACT in m, force at a limit in N)"),
        "text": ("", "description (operator events: the command, e.g. arm)"),
        "details": ("", "JSON with more (the arm command: source, model, condition)"),
    },
}

LOOKUPS: Final[dict[str, tuple[str, str]]] = {
    "subtasks": ("samples.raw_label, label, truth", "subtask code and its name"),
    "phases": ("samples.phase", "trial phase code and its name"),
    "safety_flags": ("samples.safety_flags", "safety flag bit and its name"),
}

SAMPLES: Final[dict[str, tuple[str, str]]] = {
    "trial_id": ("", "trials.id (the database trial)"),
    "seq": ("", "loop cycle number since the controller process started"),
    "t_s": ("s", "controller clock (monotonic since process start; simulation: plant time)"),
    "controller_trial_id": ("", "the record's own trial id (trials.controller_trial_id)"),
    "x_m": ("m", "position along the drilling axis X (robot frame)"),
    "v_mps": ("m/s", "measured end-effector velocity along X"),
    "v_adm_mps": ("m/s", "admittance output before the safety layer"),
    "v_ref_mps": ("m/s", "velocity command sent to the robot (after safety)"),
    "f_int_n": ("N", "interaction force F_int at the robot-side sensor"),
    "f_h_n": ("N", "human force F_h at the handle sensor"),
    "m": ("kg s^(alpha-1)", "admittance mass m (kg when alpha = 1)"),
    "b_nspm": ("N s/m", "admittance damping b"),
    "alpha": ("1", "fractional order alpha (1: IOAC)"),
    "depth_m": ("m", "drill depth below the surface (0 before Contact)"),
    "energy_j": ("J", "passivity observer: energy into the controller port since arm"),
    "p_idle": ("1", "class probability of Idle from the subtask source"),
    "p_driving": ("1", "class probability of Driving"),
    "p_contact": ("1", "class probability of Contact"),
    "compute_us": ("us", "this cycle's compute time"),
    "lateness_us": ("us", "how late this cycle started"),
    "safety_flags": ("", "safety_flags bits raised"),
    "robot_seq": ("", "sequence number of the robot state packet used"),
    "raw_label": ("", "subtask source's label (subtasks.code)"),
    "label": ("", "processed label after the subtask processor (subtasks.code)"),
    "truth": ("", "ground-truth subtask (simulation only; -1 unknown)"),
    "phase": ("", "trial phase (phases.code)"),
    "t_since_arm_s": ("s", "time since the attempt was armed: t_s minus its first record's t_s"),
}

OTHERS: Final[dict[str, dict[str, tuple[str, str]]]] = {
    "manifest": {
        "key": ("", "manifest key, nested keys joined by dots"),
        "value": ("", "its value (text, or JSON)"),
    },
    "trial_table": {c.name: (c.unit, c.meaning) for c in TRIAL_COLUMNS},
    "dictionary": {
        "table": ("", "table (file name without suffix)"),
        "column": ("", "column name"),
        "unit": ("", "unit (SI; 1: dimensionless; UTC: a time)"),
        "meaning": ("", "what the column holds"),
    },
}

TABLE_MEANINGS: Final = {
    "trial_table": "one row per trial attempt: counts or not and why, and the paper's metrics "
    "(the trials.csv of phrilab analyze; docs/analysis.md)",
}


def describe(table: str, column: str) -> tuple[str, str]:
    """(unit, meaning) of a column; KeyError for a column nobody described."""
    if table in ENTITIES:
        return ENTITIES[table][column]
    if table in LOOKUPS:
        target, what = LOOKUPS[table]
        return ("", f"{what} ({target})" if column == "code" else f"name of the code ({target})")
    if table == "samples":
        return SAMPLES[column]
    return OTHERS[table][column]


def dictionary_rows(tables: dict[str, list[str]]) -> list[tuple[str, str, str, str]]:
    """(table, column, unit, meaning) for the given {table: column names}, in that order."""
    return [(t, c, *describe(t, c)) for t, cols in tables.items() for c in cols]


__all__ = ["describe", "dictionary_rows"]
