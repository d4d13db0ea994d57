"""Classifier datasets (analysis/datasets.py): windows, labels, the split, normalisation, bad input,
trial files and the trial database."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from analysis.datasets import (
    DatasetConfig,
    LabelledTrial,
    build_dataset,
    fingerprint,
    labelled_trial,
    load_database,
    load_folder,
    normalisation,
    split_trials,
    trial_windows,
    window_ends,
)
from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING, IDLE
from controller.wire import TrialPhase, empty_records

RATE = 500.0


def synthetic(
    key: str = "t1",
    n: int = 400,
    onsets: tuple[int, int] = (100, 250),
    participant: str = "P01",
    condition: str = "C1",
    offset: float = 0.0,
    retract_at: int | None = None,
) -> LabelledTrial:
    """Records whose features encode the sample index: v = k, F_int = 1000 + k, F_h = -k."""
    rec = empty_records(n)
    k = np.arange(n, dtype=float)
    rec["seq"] = np.arange(n)
    rec["t_s"] = k / RATE
    rec["v_mps"] = k + offset
    rec["f_int_n"] = 1000.0 + k + offset
    rec["f_h_n"] = -k + offset
    rec["truth"] = IDLE
    rec["truth"][onsets[0] :] = DRIVING
    rec["truth"][onsets[1] :] = CONTACT
    rec["phase"] = TrialPhase.DRIVING
    if retract_at is not None:
        rec["phase"][retract_at:] = TrialPhase.TARGET
    return labelled_trial(rec, key=key, participant=participant, condition=condition, rate_hz=RATE)


def test_windows_are_time_major_and_labelled_at_their_last_sample() -> None:
    t = synthetic()
    x, y = trial_windows(t, window=60, stride=1)
    assert x.shape == (400 - 59, 180) and y.shape == (400 - 59,)
    j = 123  # the window ending at sample 59 + 123
    end = 59 + j
    w = x[j].reshape(60, 3)
    assert np.array_equal(w[:, 0], np.arange(end - 59, end + 1))  # oldest first
    assert np.array_equal(w[-1], [end, 1000 + end, -end])  # (v, F_int, F_h) per step
    assert y[j] == t.labels[end]
    assert (y == t.labels[59:]).all()


def test_stride_gap_and_retract_limit_the_windows() -> None:
    t = synthetic(retract_at=300)
    ends = window_ends(t, 60, stride=7)
    assert ends[0] == 59 and np.all(np.diff(ends) == 7) and ends[-1] < 300
    whole = synthetic(retract_at=300)
    whole = LabelledTrial(**{**whole.__dict__, "end": len(whole.records)})
    assert window_ends(whole, 60)[-1] == 399
    gap = synthetic()
    gap.records["seq"][200:] += 5  # 5 cycles were not recorded after sample 199
    ends = window_ends(gap, 60)
    assert not np.any((ends >= 200) & (ends < 259))  # no window spans the jump
    assert 199 in ends and 259 in ends


def test_split_never_puts_one_trial_or_participant_on_both_sides() -> None:
    trials = [synthetic(f"P{p}-{r}", participant=f"P{p}") for p in range(4) for r in range(3)]
    tr, va = split_trials(trials, DatasetConfig(validation_fraction=0.25, seed=3))
    assert {t.key for t in tr}.isdisjoint({t.key for t in va}) and len(va) == 3
    tr, va = split_trials(trials, DatasetConfig(split_by="participant", seed=3))
    assert {t.participant for t in tr}.isdisjoint({t.participant for t in va})
    assert len(va) == 3  # one of four participants, all their trials
    data = build_dataset(trials, DatasetConfig(stride=10, split_by="participant"))
    train_keys = {data.train.keys[i] for i in data.train.trial}
    val_keys = {data.validation.keys[i] for i in data.validation.trial}
    assert train_keys.isdisjoint(val_keys)


def test_normalisation_comes_from_the_training_part_only() -> None:
    trials = [synthetic(f"t{i}", offset=100.0 * i) for i in range(4)]
    data = build_dataset(trials, DatasetConfig(stride=5, seed=2))
    train = [t for t in trials if t.key in data.train.keys]
    sig = np.concatenate([t.signals for t in train])
    assert np.allclose(data.mean, sig.mean(axis=0)) and np.allclose(data.std, sig.std(axis=0))
    everything = np.concatenate([t.signals for t in trials])
    assert not np.allclose(data.mean, everything.mean(axis=0))
    x, y = data.validation.batch(np.arange(3))
    raw = data.validation.raw(np.arange(3)).reshape(3, 180)
    assert np.allclose(x, (raw - np.tile(data.mean, 60)) / np.tile(data.std, 60), atol=1e-5)
    assert (y == data.validation.labels[:3]).all()


def test_asinh_statistics_are_of_the_transformed_features() -> None:
    trials = [synthetic(f"t{i}", offset=3.0 * i) for i in range(3)]
    cfg = DatasetConfig(transform="asinh", scale=(2.0, 5.0, 0.5))
    mean, std = normalisation(trials, cfg)
    g = np.arcsinh(np.concatenate([t.signals for t in trials]) / np.array([2.0, 5.0, 0.5]))
    assert np.allclose(mean, g.mean(axis=0)) and np.allclose(std, g.std(axis=0))


def _nan(trials: list[LabelledTrial]) -> None:
    trials[1].records["f_h_n"][77] = np.nan


@pytest.mark.parametrize(
    "make, message",
    [
        (
            lambda: [synthetic(f"t{i}", onsets=(100, 400)) for i in range(3)],
            "no windows of class 'contact'",
        ),
        (lambda: [synthetic(f"t{i}", n=50) for i in range(3)], "shorter than the 60-sample"),
        (lambda: [synthetic("only")], "at least 2 trials"),
        (lambda: [synthetic("a"), synthetic("a")], "appears twice"),
    ],
)
def test_datasets_that_cannot_train_are_refused(
    make: Callable[[], list[LabelledTrial]], message: str
) -> None:
    with pytest.raises(InputError, match=message):
        build_dataset(make(), DatasetConfig())


def test_a_non_finite_sample_is_named() -> None:
    trials = [synthetic(f"t{i}") for i in range(3)]
    _nan(trials)
    with pytest.raises(InputError, match=r"t1: non-finite f_h_n at sample 77 \(t = 0.154 s\)"):
        build_dataset(trials, DatasetConfig())


def test_fingerprint_follows_content_not_order() -> None:
    a, b = synthetic("a"), synthetic("b")
    assert fingerprint([a, b]) == fingerprint([b, a])
    changed = synthetic("b")
    changed.records["f_h_n"][10] += 0.5
    changed = labelled_trial(
        changed.records, key="b", participant="P01", condition="C1", rate_hz=RATE
    )
    assert fingerprint([a, changed]) != fingerprint([a, b])


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from analysis.study import preset, simulate_study, write_study

    spec = preset("paper-testing", participants=2, reps=1, profile="fast", seed=3)
    out = tmp_path_factory.mktemp("study") / "s"
    write_study(simulate_study(spec, jobs=1), out)
    return out


def test_a_study_folder_loads_with_its_ground_truth(study: Path) -> None:
    trials = load_folder(study)
    assert len(trials) == 6 and {t.condition for t in trials} == {"C1", "C2", "C3"}
    assert {t.participant for t in trials} == {"P01", "P02"}
    for t in trials:
        assert t.label_source == "truth" and np.array_equal(t.labels, t.records["truth"])
        assert t.end < len(t.records) and t.records["phase"][t.end] == TrialPhase.TARGET
        assert t.key.startswith("trials/") and t.rate_hz == RATE
    data = build_dataset(trials, DatasetConfig(stride=3))
    assert data.info["label_sources"] == {"truth": 6} and all(data.info["train_class_counts"])


def test_a_folder_without_trials_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="holds no .phtrial files"):
        load_folder(tmp_path)
    with pytest.raises(InputError, match="is not a folder"):
        load_folder(tmp_path / "missing")


def test_database_trials_use_the_best_labels(study: Path, tmp_path: Path) -> None:
    from server.db import make_engine, make_sessionmaker
    from server.migrate import upgrade
    from server.models import (
        Label,
        LabelSource,
        Participant,
        Protocol,
        StudySession,
        Subtask,
        Trial,
        TrialStatus,
    )
    from server.orders import OrderPolicy
    from server.samples import append_samples
    from server.settings import sqlite_url

    files = load_folder(study)[:3]
    url = sqlite_url(tmp_path / "db.sqlite")
    upgrade(url)
    engine = make_engine(url)
    with make_sessionmaker(engine)() as s:
        protocol = Protocol(
            name="p",
            conditions=[{"name": "C1"}],
            repetitions=1,
            order_policy=OrderPolicy.SHARED,
            seed=1,
        )
        person = Participant(code="P09")
        sess = StudySession(
            participant=person,
            protocol=protocol,
            condition_order=["C1"] * 3,
            order_seed=1,
            order_inputs={},
        )
        ids = []
        for slot, f in enumerate(files):
            status = TrialStatus.ABORTED if slot == 2 else TrialStatus.COMPLETED
            trial = Trial(
                session=sess,
                slot=slot,
                condition_name=f.condition,
                condition={},
                target_depth_m=0.005,
                status=status,
            )
            s.add(trial)
            s.flush()
            append_samples(s, trial.id, f.records)
            ids.append(trial.id)
        t_d = float(files[0].records["t_s"][400])
        s.add(
            Label(
                trial_id=ids[0], subtask=Subtask.DRIVING, onset_t_s=t_d, source=LabelSource.MANUAL
            )
        )
        s.add(
            Label(trial_id=ids[0], subtask=Subtask.CONTACT, onset_seq=900, source=LabelSource.AUTO)
        )
        s.commit()
    engine.dispose()
    got = {t.key: t for t in load_database(url)}
    assert sorted(got) == [f"db:{ids[0]}", f"db:{ids[1]}"]  # the aborted trial is left out
    first = got[f"db:{ids[0]}"]
    assert first.participant == "P09" and first.label_source == "contact:auto,driving:manual"
    assert (first.labels[:400] == IDLE).all() and (first.labels[400:900] == DRIVING).all()
    assert (first.labels[900:] == CONTACT).all()
    second = got[f"db:{ids[1]}"]
    assert second.label_source == "truth"
    assert np.array_equal(second.labels, files[1].records["truth"])
