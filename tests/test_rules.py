"""The rule baseline (controller.sources.RulesSource, RuleParams) and its tuning
(analysis/rules.py): the loop's implementation against the vectorised cues, the one-row path
against the batch, hysteresis against a loop, and the tuning against a brute-force search."""

from __future__ import annotations

import numpy as np
import pytest
from test_evaluation import loop_trials
from test_training import trials as synthetic_trials

from analysis.datasets import LabelledTrial
from analysis.evaluation import evaluate, source_labeller
from analysis.rules import Cues, RuleGrid, hysteresis, trailing_mean, tune_rules
from controller.errors import InputError
from controller.sources import Observation, RuleParams, RulesSource, tuned_rule_params
from controller.subtask import CONTACT, DRIVING, IDLE

RATE = 500.0
PARAMS = [
    RuleParams(),  # the audit's rule
    RuleParams(
        contact_window_s=0.02,
        contact_on_n=3.0,
        contact_off_n=1.5,
        grip_window_s=0.06,
        grip_on_n=1.5,
        grip_off_n=0.9,
        spread_n=None,
        moving_mps=0.005,
    ),
]


def test_trailing_mean_and_hysteresis_against_loops() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(0, 1, 300)
    n = 7
    want = [x[max(0, i - n + 1) : i + 1].mean() for i in range(x.size)]
    assert np.allclose(trailing_mean(x, n), want, rtol=0, atol=1e-12)
    starts = np.zeros(x.size, dtype=bool)
    starts[[0, 150]] = True
    got = hysteresis(x, 0.5, -0.2, starts)
    state = False
    for i, v in enumerate(x):
        state = False if starts[i] else state
        state = bool(v > 0.5) or (state and bool(v >= -0.2))
        assert got[i] == state, i


@pytest.fixture(scope="module")
def sim_trials() -> list[LabelledTrial]:
    return loop_trials(RulesSource(3, RATE), n=3)


@pytest.mark.parametrize("params", PARAMS)
def test_the_loops_rules_are_the_vectorised_cues(
    params: RuleParams, sim_trials: list[LabelledTrial]
) -> None:
    online = source_labeller(lambda b, r: RulesSource(b, r, params))(sim_trials)
    offline = Cues(sim_trials).labels(params)
    for a, b in zip(online, offline, strict=True):
        assert np.array_equal(a, b)
    assert len(np.unique(np.concatenate(online))) == 3


def test_one_row_on_python_floats_is_the_batch(sim_trials: list[LabelledTrial]) -> None:
    params = PARAMS[1]
    batch = source_labeller(lambda b, r: RulesSource(b, r, params))(sim_trials)
    for t, want in zip(sim_trials, batch, strict=True):
        src = RulesSource(1, RATE, params)
        assert src._scalar
        src.reset()
        rec = t.records
        got = np.empty(len(rec), dtype=np.int8)
        for k in range(len(rec)):
            src.update(
                Observation(
                    t_s=float(rec["t_s"][k]),
                    x_m=float(rec["x_m"][k]),
                    v_mps=float(rec["v_mps"][k]),
                    f_int_n=float(rec["f_int_n"][k]),
                    f_h_n=float(rec["f_h_n"][k]),
                    truth=-1,
                )
            )
            got[k] = src.raw[0]
        assert np.array_equal(got, want)


def _obs(
    batch: int, v: float | list[float], f_int: float | list[float], f_h: float | list[float]
) -> Observation:
    def col(x: float | list[float]) -> np.ndarray:
        return np.broadcast_to(np.asarray(x, dtype=float), (batch,)).copy()

    return Observation(
        t_s=col(0.0),
        x_m=col(0.0),
        v_mps=col(v),
        f_int_n=col(f_int),
        f_h_n=col(f_h),
        truth=np.full(batch, -1, dtype=np.int8),
    )


def test_rules_on_steps_hysteresis_and_reset() -> None:
    p = RuleParams(contact_on_n=4.0, contact_off_n=2.0, spread_n=None)
    src = RulesSource(3, RATE, p)
    for _ in range(100):  # idle; a 3 N grip; a 30 N push against the workpiece (F_int 20)
        src.update(_obs(3, 0.0, [0.0, 3.0, 20.0], [0.0, 3.0, 30.0]))
    assert src.raw.tolist() == [IDLE, DRIVING, CONTACT]
    for _ in range(100):  # the workpiece's force drops to 3 N: still Contact (off below 2 N)
        src.update(_obs(3, 0.0, [0.0, 3.0, 27.0], [0.0, 3.0, 30.0]))
    assert src.raw[2] == CONTACT
    for _ in range(100):
        src.update(_obs(3, 0.0, [0.0, 3.0, 29.0], [0.0, 3.0, 30.0]))
    assert src.raw[2] == DRIVING
    src.reset(np.array([1]))
    src.update(_obs(3, 0.0, 0.0, 0.0))
    assert src.raw.tolist()[1] == IDLE and src.probs[1].tolist() == [1.0, 0.0, 0.0]


@pytest.mark.parametrize("batch", [1, 2])
def test_a_non_finite_sample_invalidates_the_row_for_the_longest_window(batch: int) -> None:
    p = RuleParams(contact_window_s=0.01, grip_window_s=0.02, spread_window_s=0.04)
    src = RulesSource(batch, RATE, p)
    longest = 20  # samples of the 40 ms spread window
    valid = []
    for k in range(60):
        f = float("nan") if k == 10 else 1.0
        src.update(_obs(batch, 0.0, 0.0, f))
        valid.append(bool(src.valid[0]))
        assert np.isfinite(src._f.sum).all()  # the NaN never enters the sums
    assert valid[:10] == [True] * 10
    assert valid[10 : 10 + longest] == [False] * longest
    assert all(valid[10 + longest :])


def test_rule_params_are_validated_and_the_shipped_ones_load() -> None:
    with pytest.raises(InputError, match="grip_on_n"):
        RuleParams(grip_on_n=0.0)
    with pytest.raises(InputError, match="off threshold"):
        RuleParams(contact_on_n=2.0, contact_off_n=3.0)
    with pytest.raises(InputError, match="unknown rule parameter 'gripn'"):
        RuleParams.from_dict({"gripn": 1.0})
    with pytest.raises(InputError, match="spread_n must be a number"):
        RuleParams.from_dict({"spread_n": "high"})
    shipped = tuned_rule_params()
    assert RulesSource(1, RATE).params == shipped
    assert RulesSource(1, RATE).describe() == {"source": "rules", **shipped.to_dict()}


def test_tuning_finds_the_grid_optimum_by_brute_force() -> None:
    data = synthetic_trials(8)
    fit = [t for t in data if t.participant in ("P0", "P1")]
    select = [t for t in data if t.participant not in ("P0", "P1")]
    grid = RuleGrid(
        contact_window_s=(0.01,),
        contact_on_n=(2.0, 8.0),
        contact_off_ratio=(1.0, 0.5),
        grip_window_s=(0.03,),
        grip_on_n=(1.0, 9.0),
        grip_off_ratio=(1.0,),
        spread=(None, (0.06, 0.3)),
        moving_mps=(None,),
    )
    result = tune_rules(fit, select, grid, top=grid.size)
    assert result.grid_size == 2 * 2 * 2 * 2 == len(result.candidates)
    fit_cues = Cues(fit)
    truth = fit_cues.truth[fit_cues.counted]
    for c in result.candidates:  # the count-matrix accuracy is the direct one
        lab = np.concatenate(fit_cues.labels(c.params))[fit_cues.counted]
        assert c.fit_raw_accuracy == pytest.approx(float((lab == truth).mean()), abs=1e-12)
    # The chosen rule is the best processed accuracy on the selection trials, evaluated here
    # independently with the loop's RulesSource.
    best = max(
        (
            evaluate(select, source_labeller(lambda b, r, p=c.params: RulesSource(b, r, p)))
            .processed["overall"]
            .accuracy,
            -i,
        )
        for i, c in enumerate(result.candidates)
    )
    chosen = result.candidates[0]
    assert chosen.select is not None
    assert chosen.select.processed["overall"].accuracy == pytest.approx(best[0], abs=1e-12)
    assert chosen.params.grip_on_n == 1.0  # a 9 N grip threshold misses the 6-10 N pushes
