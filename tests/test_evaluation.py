"""Classifier evaluation (analysis/evaluation.py): metrics against hand-computed and independently
computed values, delays, and the offline labels against what the loop itself recorded."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.datasets import LabelledTrial, labelled_trial
from analysis.evaluation import (
    classification_metrics,
    delay_stats,
    evaluate,
    mlp_labeller,
    mlp_raw_labels,
    process,
    recorded_labeller,
    source_labeller,
    transition_delays,
)
from controller.loop import LoopConfig
from controller.mlp import MlpModel, MlpSource, encode_model, model_from_bytes
from controller.sim.material import load_material
from controller.sim.participant import FAST, draw_trial
from controller.sim.plant import PlantConfig, Scene
from controller.sim.runner import run_trials
from controller.sources import RulesSource, SubtaskSource
from controller.subtask import CONTACT, DRIVING, IDLE
from controller.trial import TrialSettings

RATE = 500.0


def test_metrics_match_a_hand_computed_example() -> None:
    truth = np.array([0, 0, 0, 1, 1, 2, 2, 2])
    pred = np.array([0, 1, 0, 1, 1, 2, 0, -1])  # -1: an invalid output, wrong, in no column
    m = classification_metrics(truth, pred)
    assert m.counts == [[2, 1, 0], [0, 2, 0], [1, 0, 1]]
    assert m.accuracy == pytest.approx(5 / 8)
    # F1: idle 2*2/(3+3), driving 2*2/(2+3), contact 2*1/(3+1); weights 3, 2, 3 of 8.
    assert m.f1_weighted == pytest.approx((3 * 4 / 6 + 2 * 4 / 5 + 3 * 2 / 4) / 8)
    assert np.allclose(m.confusion, [[2 / 3, 1 / 3, 0], [0, 1, 0], [1 / 3, 0, 1 / 3]])
    assert m.to_dict().keys() == {"accuracy", "f1_weighted", "confusion"}


def f1_weighted_by_loops(truth: list[int], pred: list[int]) -> float:
    """Precision and recall per class, F1 = 2PR/(P+R), weighted by true counts."""
    total = 0.0
    for c in range(3):
        tp = sum(1 for t, p in zip(truth, pred, strict=True) if t == c and p == c)
        fp = sum(1 for t, p in zip(truth, pred, strict=True) if t != c and p == c)
        fn = sum(1 for t, p in zip(truth, pred, strict=True) if t == c and p != c)
        prec = tp / (tp + fp) if tp + fp else 0.0
        rec = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        total += f1 * sum(1 for t in truth if t == c)
    return total / len(truth)


@pytest.mark.parametrize("seed", range(5))
def test_weighted_f1_matches_an_independent_computation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = rng.integers(0, 3, 300)
    pred = np.where(rng.random(300) < 0.7, truth, rng.integers(0, 3, 300))
    if seed == 4:
        pred[pred == 2] = 1  # a class never predicted
    m = classification_metrics(truth, pred)
    assert m.f1_weighted == pytest.approx(f1_weighted_by_loops(truth.tolist(), pred.tolist()))
    assert m.accuracy == pytest.approx(float(np.mean(truth == pred)))
    rows = np.array(m.confusion)
    assert np.allclose(rows.sum(axis=1), 1.0)


def test_unknown_truth_is_left_out() -> None:
    m = classification_metrics(np.array([-1, 0, 1]), np.array([2, 0, 1]))
    assert m.n == 2 and m.accuracy == 1.0


def test_delays_and_misses() -> None:
    truth = np.array([IDLE] * 100 + [DRIVING] * 200 + [CONTACT] * 200, dtype=np.int8)
    proc = np.array([IDLE] * 130 + [DRIVING] * 210 + [CONTACT] * 160, dtype=np.int8)
    assert transition_delays(truth, proc, RATE) == {"driving": 60.0, "contact": 80.0}
    early = np.array([IDLE] * 90 + [CONTACT] * 410, dtype=np.int8)  # jumps straight to Contact
    assert transition_delays(truth, early, RATE) == {"driving": -20.0, "contact": -420.0}
    never = np.full(500, IDLE, dtype=np.int8)
    assert transition_delays(truth, never, RATE) == {"driving": None, "contact": None}
    no_contact = truth.copy()
    no_contact[no_contact == CONTACT] = DRIVING
    assert transition_delays(no_contact, proc, RATE)["contact"] is False
    s = delay_stats([10.0, 20.0, 30.0, 40.0, None])
    assert (s.median, s.mean, s.misses, s.n) == (25.0, 25.0, 1, 4)
    assert s.p90 == pytest.approx(37.0)  # linear interpolation between 30 and 40
    assert delay_stats([None]).to_dict() == {"median": None, "mean": None, "p90": None, "misses": 1}


def random_model() -> MlpModel:
    """Random weights whose verdicts visit all three classes on `loop_trials` (seed 4)."""
    rng = np.random.default_rng(4)
    shapes = [(180, 75)] + [(75, 75)] * 4 + [(75, 3)]
    ks = [rng.uniform(-0.3, 0.3, s).astype(np.float32) for s in shapes]
    bs = [rng.normal(0, 0.3, s[1]).astype(np.float32) for s in shapes]
    data = encode_model(
        ks,
        bs,
        mean=np.array([0.01, 5.0, 5.0]),
        std=np.array([0.02, 8.0, 8.0]),
        window=60,
        rate_hz=RATE,
    )
    return model_from_bytes(data, "random")


def loop_trials(source: SubtaskSource, n: int = 3) -> list[LabelledTrial]:
    """n short simulated trials with `source` in the loop (6 s timeout)."""
    from controller.conditions import resolve

    rng = np.random.default_rng(5)
    scenes = [
        Scene(
            participant=FAST,
            intent=draw_trial(FAST, rng),
            material=load_material("plywood"),
            rpm=2000.0,
            surface_m=0.12,
            seed=100 + i,
        )
        for i in range(n)
    ]
    conds = resolve(("C1", "C2", "C3"))[:n]
    loop = LoopConfig(rate_hz=RATE, trial=TrialSettings(timeout_s=6.0))
    runs = run_trials(scenes, conds, lambda b, r: source, loop, PlantConfig(rate_hz=RATE))
    return [
        labelled_trial(r.records, key=f"t{i}", participant="P01", condition=c.name, rate_hz=RATE)
        for i, (r, c) in enumerate(zip(runs, conds, strict=True))
    ]


def test_offline_mlp_labels_are_the_loops_bit_for_bit() -> None:
    model = random_model()
    trials = loop_trials(MlpSource(model, 3, batch_invariant=True))
    raws = mlp_labeller(model)(trials)
    for t, raw in zip(trials, raws, strict=True):
        assert np.array_equal(raw, t.records["raw_label"])
        assert np.array_equal(mlp_raw_labels(model, t), raw)
    assert len(np.unique(np.concatenate(raws))) >= 2  # the model does change its mind
    procs = process(raws, RATE)
    for t, proc in zip(trials, procs, strict=True):
        assert np.array_equal(proc, t.records["label"])


def test_offline_rules_labels_are_the_loops() -> None:
    trials = loop_trials(RulesSource(3, RATE))
    raws = source_labeller(lambda b, r: RulesSource(b, r))(trials)
    for t, raw in zip(trials, raws, strict=True):
        assert np.array_equal(raw, t.records["raw_label"])
    ev = evaluate(trials, recorded_labeller, source="recorded")
    for t, proc in zip(trials, ev.processed_labels, strict=True):
        assert np.array_equal(proc, t.records["label"])


def test_evaluation_json_layout_and_per_condition_numbers() -> None:
    trials = loop_trials(RulesSource(3, RATE))
    ev = evaluate(trials, recorded_labeller, source="recorded")
    out = ev.to_json()
    assert out.keys() == {"raw", "processed", "delay_ms", "false_transitions"}
    assert out["raw"].keys() == {"overall", "by_condition"}
    assert out["processed"]["by_condition"].keys() == {"C1", "C2", "C3"}
    assert out["delay_ms"].keys() == {"driving", "contact"}
    assert out["delay_ms"]["contact"].keys() == {"median", "mean", "p90", "misses"}
    t = trials[1]
    part = slice(0, t.end)
    want = classification_metrics(t.labels[part], t.records["raw_label"][part])
    assert out["raw"]["by_condition"]["C2"] == want.to_dict()
    assert 0.0 <= out["processed"]["overall"]["accuracy"] <= 1.0


def test_false_transitions_count_changes_to_a_wrong_class() -> None:
    from analysis.evaluation import false_transitions

    truth = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, -1])
    good = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 0])  # late, never wrong at a change
    bad = np.array([0, 2, 0, 1, 0, 1, 2, 1, 2, 2])  # phantom Contact, flicker back to Idle...
    assert false_transitions(truth, good) == 0
    assert false_transitions(truth, bad) == 3
