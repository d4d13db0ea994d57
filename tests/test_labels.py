"""Automatic onsets (analysis/labels.py): the smoothing, synthetic onsets with known times,
and the onset error on simulated trials against their ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.labels import (
    OnsetConfig,
    labels_from_onsets,
    moving_average,
    onset_indices,
    onset_report,
    suggest_onsets,
)
from controller.errors import InputError
from controller.subtask import CONTACT, DRIVING, IDLE, UNKNOWN

RATE = 500.0


def test_moving_average_is_a_centred_mean() -> None:
    x = np.random.default_rng(0).normal(size=50)
    got = moving_average(x, 5)
    naive = [x[max(0, i - 2) : i + 3].mean() for i in range(50)]  # window i-2 .. i+2
    assert np.allclose(got, naive)
    assert np.allclose(moving_average(x, 4)[10], x[8:12].mean())


def scene(
    n: int = 3000,
    d: int = 800,
    c: int = 2000,
    noise: float = 0.05,
    decel: bool = True,
    seed: int = 0,
) -> tuple[np.ndarray, ...]:
    """Idle, then F_h ramps up at d (tremor + push), contact at c: F_int drops below F_h."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    k = np.arange(n)
    f_h = np.where(k >= d, np.minimum((k - d) / 100.0, 1.0) * 8.0, 0.0)
    sep = np.where(k >= c, np.minimum((k - c) / 10.0, 1.0) * 10.0, 0.0)
    v = np.where(k >= d, 0.02, 0.0)
    if decel:
        v = np.where(k >= c, 0.005, v)
    f_int = f_h - sep
    return (t, v, f_int + rng.normal(0, noise, n), f_h + rng.normal(0, noise, n))


def test_synthetic_onsets_are_found_where_they_are() -> None:
    d, c = onset_indices(*scene())
    assert d is not None and c is not None
    assert 820 <= d <= 830  # the ramp (8 N in 100 samples) crosses the 2 N threshold at 825
    assert 1995 <= c <= 2005


def test_no_force_means_no_driving_and_no_contact() -> None:
    t, v, f_int, f_h = scene(d=10_000, c=10_000)
    assert onset_indices(t, v, f_int, f_h) == (None, None)


def test_deceleration_is_required_only_when_asked() -> None:
    args = scene(decel=False)
    assert onset_indices(*args)[1] is not None
    assert onset_indices(*args, OnsetConfig(require_deceleration=True))[1] is None


def test_a_noisier_sensor_raises_the_thresholds() -> None:
    quiet = onset_indices(*scene(noise=0.3, seed=1), OnsetConfig())
    assert quiet[0] is not None and abs(quiet[0] - 800) < 60  # no false start in the noise


def test_bad_input_is_refused() -> None:
    t, v, f_int, f_h = scene()
    f_h[5] = np.nan
    with pytest.raises(InputError, match="non-finite sample at index 5"):
        onset_indices(t, v, f_int, f_h)
    with pytest.raises(InputError, match="equal length"):
        onset_indices(t[:-1], v, f_int, f_h)
    with pytest.raises(InputError, match="below the high"):
        OnsetConfig(driving_low_n=1.0, driving_high_n=0.5)


def test_labels_from_onsets() -> None:
    t = np.arange(10) / 10.0
    assert labels_from_onsets(t, 0.3, 0.7).tolist() == [0, 0, 0, 1, 1, 1, 1, 2, 2, 2]
    assert labels_from_onsets(t, 0.3, None).tolist() == [IDLE] * 3 + [DRIVING] * 7
    assert (labels_from_onsets(t, None, None) == UNKNOWN).all()
    with pytest.raises(InputError, match="before the Driving onset"):
        labels_from_onsets(t, 0.5, 0.2)
    assert CONTACT == 2


@pytest.fixture(scope="module")
def trials() -> list[tuple[str, np.ndarray]]:
    from analysis.study import preset, simulate_study

    spec = preset("paper-testing", participants=2, reps=1, profile="fast", seed=4)
    result = simulate_study(spec, jobs=1)
    return [
        (str(t.trial_id), r.records) for t, r in zip(result.plan.trials, result.runs, strict=True)
    ]


def test_onset_errors_on_simulated_trials_are_small(
    trials: list[tuple[str, np.ndarray]],
) -> None:
    report = onset_report(trials)
    err = report["errors_ms"]
    assert isinstance(err, dict)
    assert err["driving"]["missed"] == 0 and err["contact"]["missed"] == 0
    # Driving: the intentional force's crossing of 2 N (the truth) within a few cycles.
    assert abs(err["driving"]["median"]) <= 30 and err["driving"]["abs_max"] <= 60
    assert abs(err["contact"]["median"]) <= 10 and err["contact"]["abs_max"] <= 30
    key, rec = trials[0]
    got = suggest_onsets(rec)
    true_d = float(rec["t_s"][np.flatnonzero(rec["truth"] >= DRIVING)[0]])
    assert got["driving"] is not None and abs(got["driving"] - true_d) < 0.3
