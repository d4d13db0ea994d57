"""Import a simulated study (`phrilab simulate --out DIR`) into the trial database.

    study = read_study("studies/testing")            # validated manifest, nothing written
    result = import_study(engine, "studies/testing")  # one transaction: all or nothing

The study's trials become sessions and trials marked `simulated`, so they are reviewed,
labelled and exported like recorded ones:

- a participant per simulated participant, coded `SIM-<fp8>-P01` (`fp8`: the first 8 hex
  digits of the study fingerprint; real codes never start with `SIM-`), its model
  parameters as JSON in `notes`;
- one locked protocol named `SIM <study> seed <seed> <fp12>` with the study's condition
  snapshots, repetitions, seed and order policy `shared` (every simulated participant runs
  the same seeded order, as in the paper);
- a completed session per participant holding that order;
- a trial per slot (attempt 1): status from the outcome, the condition snapshot, samples
  (`server.samples.append_samples`), the true onsets as labels of source `truth`, and any
  events the trial file carries.

A study is identified by its fingerprint: the SHA-256 of its manifest without the wall-clock
time, so simulating the same spec twice gives the same fingerprint. Importing a study whose
fingerprint is already in the database is refused. Every file is checked while the one
transaction runs; any problem rolls everything back and is reported as one line.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from sqlalchemy import Engine, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from controller import wire
from controller.errors import InputError
from controller.trial import TrialSettings
from controller.trialfile import TrialFile, read_trial
from server.db import make_sessionmaker
from server.migrate import current_revision
from server.models import (
    EVENT_KIND_FROM_WIRE,
    Event,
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
)
from server.onsets import seq_at
from server.orders import OrderPolicy
from server.samples import append_samples

MANIFEST_NAME: Final = "study.json"
CODE_PREFIX: Final = "SIM-"
"""Participant codes of imported simulated participants start with this."""

STATUS_FROM_OUTCOME: Final = {
    "done": TrialStatus.COMPLETED,
    "aborted": TrialStatus.ABORTED,
    "faulted": TrialStatus.FAULTED,
}

STATION: Final = "simulation"
"""`sessions.station` of imported studies."""


@dataclass(frozen=True)
class StudyTrial:
    """One trial entry of a study manifest."""

    file: Path
    participant: str
    slot: int  # 1-based, as the simulator numbers them
    condition: str
    rep: int
    outcome: str
    records: int
    onsets_s: dict[str, float | None]


@dataclass(frozen=True)
class SimulatedStudy:
    """A validated study folder (the trial files themselves are read during the import)."""

    folder: Path
    name: str
    seed: int
    reps: int
    conditions: list[dict[str, Any]]  # snapshots, in the spec's order
    order: list[str]
    participants: list[dict[str, Any]]
    trials: list[StudyTrial]
    spec: dict[str, Any]
    software_version: str
    fingerprint: str

    @property
    def protocol_name(self) -> str:
        return f"SIM {self.name[:80]} seed {self.seed} {self.fingerprint[:12]}"

    def participant_code(self, code: str) -> str:
        return f"{CODE_PREFIX}{self.fingerprint[:8]}-{code}"


@dataclass(frozen=True)
class ImportResult:
    study: str
    fingerprint: str
    protocol_id: int
    protocol_name: str
    participant_codes: list[str]
    session_ids: list[int]
    n_trials: int
    n_samples: int
    n_labels: int
    n_events: int = 0
    trial_ids: list[int] = field(default_factory=list)


def _need(obj: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    value = obj.get(key) if isinstance(obj, dict) else None
    if isinstance(value, bool) and kind is not bool or not isinstance(value, kind):
        raise InputError(f"{where}: {key!r} is missing or not a {_kind_name(kind)}")
    return value


def _kind_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(k.__name__ for k in kinds)


def fingerprint(manifest: dict[str, Any]) -> str:
    """SHA-256 (hex) of the manifest's canonical JSON without its wall-clock time."""
    stable = {k: v for k, v in manifest.items() if k != "wall_s"}
    text = json.dumps(stable, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def read_study(folder: str | Path) -> SimulatedStudy:
    """Read and check a study folder's manifest: structure, the shared order, every trial
    file present. Raises InputError naming the first problem."""
    root = Path(folder).expanduser()
    if not root.is_dir():
        raise InputError(f"{root} is not a folder (give the folder `phrilab simulate` wrote)")
    path = root / MANIFEST_NAME
    where = str(path)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{root} has no {MANIFEST_NAME}: not a simulated study folder") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{where}: unreadable ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != "phrilab-study":
        raise InputError(f"{where}: not a phrilab study manifest (format is not phrilab-study)")

    spec = _need(manifest, "spec", dict, where)
    name = _need(spec, "name", str, f"{where} spec")
    seed = _need(spec, "seed", int, f"{where} spec")
    reps = _need(spec, "reps", int, f"{where} spec")
    names = _need(spec, "conditions", list, f"{where} spec")
    snapshots = _need(manifest, "conditions", dict, where)
    conditions = []
    for cname in names:
        snap = snapshots.get(cname) if isinstance(cname, str) else None
        if not isinstance(snap, dict) or snap.get("name") != cname:
            raise InputError(f"{where}: condition {cname!r} has no snapshot in 'conditions'")
        conditions.append(snap)
    order = _need(manifest, "order", list, where)
    if sorted(order) != sorted(c for c in names for _ in range(reps)):
        raise InputError(f"{where}: 'order' is not the conditions x {reps} repetitions")
    participants = _need(manifest, "participants", list, where)
    codes = [_need(p, "code", str, f"{where} participant") for p in participants]
    if not codes or len(set(codes)) != len(codes):
        raise InputError(f"{where}: participant codes are missing or repeated")
    version = _need(manifest, "software_version", str, where)

    trials = []
    seen: set[tuple[str, int]] = set()
    for i, entry in enumerate(_need(manifest, "trials", list, where)):
        at = f"{where} trial {i}"
        rel = _need(entry, "file", str, at)
        file = (root / rel).resolve()
        if not file.is_relative_to(root.resolve()):
            raise InputError(f"{at}: file {rel!r} is outside the study folder")
        if not file.is_file():
            raise InputError(f"{at}: trial file {rel} is missing")
        trial = StudyTrial(
            file=file,
            participant=_need(entry, "participant", str, at),
            slot=_need(entry, "slot", int, at),
            condition=_need(entry, "condition", str, at),
            rep=_need(entry, "rep", int, at),
            outcome=_need(entry, "outcome", str, at),
            records=_need(entry, "records", int, at),
            onsets_s=_need(entry, "onsets_s", dict, at),
        )
        if trial.participant not in codes:
            raise InputError(f"{at}: unknown participant {trial.participant!r}")
        if not 1 <= trial.slot <= len(order) or order[trial.slot - 1] != trial.condition:
            raise InputError(f"{at}: slot {trial.slot} does not run {trial.condition!r}")
        if trial.outcome not in STATUS_FROM_OUTCOME:
            raise InputError(f"{at}: unknown outcome {trial.outcome!r}")
        if (trial.participant, trial.slot) in seen:
            raise InputError(f"{at}: {trial.participant} slot {trial.slot} appears twice")
        seen.add((trial.participant, trial.slot))
        trials.append(trial)
    if len(trials) != len(codes) * len(order):
        raise InputError(
            f"{where}: {len(trials)} trials listed, {len(codes)} participants x "
            f"{len(order)} slots expected"
        )
    return SimulatedStudy(
        folder=root,
        name=name,
        seed=seed,
        reps=reps,
        conditions=conditions,
        order=list(order),
        participants=participants,
        trials=trials,
        spec=spec,
        software_version=version,
        fingerprint=fingerprint(manifest),
    )


def find_imported(db: Session, study: SimulatedStudy) -> Protocol | None:
    """The protocol an earlier import of this study made, if any."""
    return db.scalar(select(Protocol).where(Protocol.name == study.protocol_name))


def import_study(
    engine: Engine,
    folder: str | Path,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> ImportResult:
    """Load the study in `folder` into the database at `engine` in one transaction.

    `progress(done, total)` is called after each trial. Raises InputError (nothing written)
    for a bad folder or trial file, or a study already imported.
    """
    study = read_study(folder)
    revision = current_revision(engine)
    if revision is None:
        raise InputError("the database has no schema yet: run `phrilab db upgrade`")
    try:
        with make_sessionmaker(engine).begin() as db:
            return _import(db, study, revision, progress)
    except IntegrityError as exc:  # e.g. the same study imported at the same moment elsewhere
        raise InputError(
            f"study {study.name!r} clashes with data already in the database "
            f"({str(exc.orig).splitlines()[0] if exc.orig else exc}); nothing was imported"
        ) from None


def _import(
    db: Session,
    study: SimulatedStudy,
    revision: str,
    progress: Callable[[int, int], None] | None,
) -> ImportResult:
    earlier = find_imported(db, study)
    if earlier is not None:
        raise InputError(
            f"study {study.name!r} (fingerprint {study.fingerprint[:12]}) is already imported "
            f"as protocol {earlier.id} {earlier.name!r}; nothing was imported"
        )
    codes = {p["code"]: study.participant_code(p["code"]) for p in study.participants}
    too_long = [c for c in codes.values() if len(c) > 32]
    if too_long:
        raise InputError(f"participant code {too_long[0]!r} is longer than 32 characters")
    taken = list(db.scalars(select(Participant.code).where(Participant.code.in_(codes.values()))))
    if taken:
        raise InputError(f"participant {taken[0]} already exists; nothing was imported")

    version_id = _software_version_id(db, study.software_version, revision)
    protocol = Protocol(
        name=study.protocol_name,
        description=(
            f"Simulated study {study.name!r} imported from {study.folder} "
            f"(study fingerprint sha256:{study.fingerprint})"
        ),
        conditions=study.conditions,
        repetitions=study.reps,
        order_policy=OrderPolicy.SHARED,
        seed=study.seed,
        target_depth_m=TrialSettings().target_depth_m,
        locked=True,
    )
    db.add(protocol)
    sessions: dict[str, StudySession] = {}
    for person in study.participants:
        participant = Participant(
            code=codes[person["code"]],
            notes=json.dumps(
                {
                    "simulated": {
                        "study": study.name,
                        "fingerprint": study.fingerprint,
                        "code": person["code"],
                        "params": person,
                    }
                }
            ),
        )
        sessions[person["code"]] = StudySession(
            participant=participant,
            protocol=protocol,
            condition_order=study.order,
            order_seed=study.seed,
            order_inputs={
                "policy": OrderPolicy.SHARED.value,
                "seed": study.seed,
                "rng_seed": study.seed,
                "conditions": [c["name"] for c in study.conditions],
                "repetitions": study.reps,
                "participant_code": participant.code,
                "generator": "analysis.study.plan_study",
                "study": {"name": study.name, "fingerprint": study.fingerprint},
            },
            status=SessionStatus.COMPLETED,
            simulated=True,
            current_slot=len(study.order),
            station=STATION,
            notes=f"simulated participant {person['code']} of study {study.name!r}",
            software_version_id=version_id,
        )
        db.add(sessions[person["code"]])
    db.flush()

    n_samples = n_labels = n_events = 0
    trial_ids = []
    ordered = sorted(study.trials, key=lambda t: (t.participant, t.slot))
    for i, entry in enumerate(ordered, start=1):
        tf = read_trial(entry.file)
        _check_trial_file(tf, entry)
        trial = _trial(tf, entry, sessions[entry.participant], version_id)
        db.add(trial)
        db.flush()
        trial_ids.append(trial.id)
        n_samples += append_samples(db, trial.id, tf.records).n_records
        for label in _truth_labels(tf, entry, study.software_version):
            label.trial_id = trial.id
            db.add(label)
            n_labels += 1
        for event in _events(tf, trial, sessions[entry.participant]):
            db.add(event)
            n_events += 1
        db.flush()
        if progress is not None:
            progress(i, len(ordered))
    return ImportResult(
        study=study.name,
        fingerprint=study.fingerprint,
        protocol_id=protocol.id,
        protocol_name=protocol.name,
        participant_codes=list(codes.values()),
        session_ids=[s.id for s in sessions.values()],
        n_trials=len(ordered),
        n_samples=n_samples,
        n_labels=n_labels,
        n_events=n_events,
        trial_ids=trial_ids,
    )


def _software_version_id(db: Session, version: str, revision: str) -> int:
    """The software_versions row of the simulator that wrote the study, added if new."""
    key = {"version": version, "wire_schema_version": wire.SCHEMA_VERSION, "db_revision": revision}
    found = db.scalar(select(SoftwareVersion.id).filter_by(**key))
    if found is not None:
        return found
    row = SoftwareVersion(**key)
    db.add(row)
    db.flush()
    return row.id


def _check_trial_file(tf: TrialFile, entry: StudyTrial) -> None:
    meta = tf.metadata
    problems = []
    if meta.get("kind") != "simulated":
        problems.append("not a simulated trial")
    if meta.get("participant") != entry.participant or meta.get("slot") != entry.slot:
        problems.append(f"participant/slot {meta.get('participant')}/{meta.get('slot')}")
    condition = meta.get("condition")
    if not isinstance(condition, dict) or condition.get("name") != entry.condition:
        problems.append("another condition")
    if len(tf.records) != entry.records:
        problems.append(f"{len(tf.records)} records instead of {entry.records}")
    if not tf.finished or tf.trailer.get("outcome") != entry.outcome:
        problems.append("unfinished or another outcome")
    if problems:
        raise InputError(f"{tf.path}: does not match {MANIFEST_NAME} ({'; '.join(problems)})")


def _trial(tf: TrialFile, entry: StudyTrial, session: StudySession, version_id: int) -> Trial:
    meta, trailer = tf.metadata, tf.trailer
    contact = _finite(entry.onsets_s.get("contact"))
    surface = _finite(meta.get("surface_m"))
    notes = {
        "simulated": {
            "rep": entry.rep,
            "seed": meta.get("seed"),
            "labels": meta.get("labels"),
            "rpm": meta.get("rpm"),
            "rate_hz": meta.get("rate_hz"),
            "material": (meta.get("material") or {}).get("name"),
            "outcome": entry.outcome,
            "reason": trailer.get("reason"),
            "hole_depth_m": trailer.get("hole_depth_m"),
            "file": tf.path.name,
        }
    }
    controller_id = meta.get("trial_id")
    return Trial(
        session_id=session.id,
        slot=entry.slot - 1,  # the database counts slots from 0
        attempt=1,
        condition_name=entry.condition,
        condition=meta["condition"],
        status=STATUS_FROM_OUTCOME[entry.outcome],
        # The plant's surface position: home is x = 0, the workpiece `surface_m` ahead.
        surface_x_m=surface if contact is not None else None,
        target_depth_m=TrialSettings().target_depth_m,
        notes=json.dumps(notes),
        simulated=True,
        controller_trial_id=controller_id if isinstance(controller_id, int) else None,
        software_version_id=version_id,
    )


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def _truth_labels(tf: TrialFile, entry: StudyTrial, version: str) -> list[Label]:
    """The simulation's true onsets: `onset_t_s` the plant's time, `onset_seq` the first
    record at or after it."""
    labels = []
    for subtask in (Subtask.DRIVING, Subtask.CONTACT):
        onset = _finite(entry.onsets_s.get(subtask.value))
        if onset is None:
            continue  # never reached (e.g. an aborted trial)
        seq = seq_at(tf.records, onset)
        labels.append(
            Label(
                subtask=subtask,
                onset_t_s=onset,
                onset_seq=seq,
                source=LabelSource.TRUTH,
                author=f"phrilab simulate {version}",
            )
        )
    return labels


def _events(tf: TrialFile, trial: Trial, session: StudySession) -> list[Event]:
    """Events the trial file carries (controller logs do; simulated trials may not)."""
    out = []
    for raw in tf.events:
        try:
            kind = EVENT_KIND_FROM_WIRE[wire.EventKind[str(raw.get("kind", "")).upper()]]
        except KeyError:
            raise InputError(f"{tf.path}: event of unknown kind {raw.get('kind')!r}") from None
        out.append(
            Event(
                trial_id=trial.id,
                session_id=session.id,
                seq=raw.get("seq"),
                t_s=raw.get("t_s"),
                kind=kind,
                code=raw.get("code"),
                value=raw.get("value"),
                text=raw.get("text") or None,
            )
        )
    return out
