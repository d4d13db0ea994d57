"""Study statistics against published values and independent computations.

Oracles: Field's repeated-measures example (published F, epsilons, p); a least-squares
model comparison for F; Box's element-wise formula for epsilon_GG; the paired t-test for two
conditions (F = t^2); scipy.stats.t.interval and a Monte-Carlo coverage check for the CI.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from analysis.statistics import (
    compare_conditions,
    compare_table,
    mean_ci,
    pairwise_paired_t,
    participant_means,
    rm_anova,
    table_from_dict,
)
from controller.errors import InputError

# Field, "Discovering Statistics Using SPSS" (3rd ed., 2009), Sec. 13: 8 celebrities x 4
# bushtucker foods (stick insect, kangaroo testicle, fish eye, witchetty grub), time to retch, s.
BUSHTUCKER = np.array(
    [
        [8, 7, 1, 6],
        [9, 5, 2, 5],
        [6, 2, 3, 8],
        [5, 3, 1, 9],
        [8, 4, 5, 8],
        [7, 5, 6, 7],
        [10, 2, 7, 2],
        [12, 6, 8, 1],
    ],
    dtype=float,
)


def test_rm_anova_matches_the_published_textbook_example() -> None:
    r = rm_anova(BUSHTUCKER)
    # Published: F(3, 21) = 3.79, p = .026; GG eps = .533 (p = .063); HF eps = .666 (p = .048);
    # SS_M = 83.13, SS_R = 153.38.
    assert (r.df1, r.df2) == (3, 21)
    assert round(r.f, 2) == 3.79
    assert round(r.p, 3) == 0.026
    assert round(r.epsilon_gg, 3) == 0.533
    assert round(r.p_gg, 3) == 0.063
    assert round(r.epsilon_hf, 3) == 0.666
    assert round(r.p_hf, 3) == 0.048
    assert r.ss_conditions == pytest.approx(83.13, abs=0.005)  # 83.125 exactly
    assert r.ss_error == pytest.approx(153.38, abs=0.005)  # 153.375 exactly


def test_rm_anova_sums_of_squares_written_out() -> None:
    y = BUSHTUCKER
    n, k = y.shape
    grand = sum(sum(row) for row in y.tolist()) / (n * k)
    col = [sum(y[i][j] for i in range(n)) / n for j in range(k)]
    row = [sum(y[i][j] for j in range(k)) / k for i in range(n)]
    ss_c = n * sum((c - grand) ** 2 for c in col)
    ss_s = k * sum((r - grand) ** 2 for r in row)
    ss_e = sum(
        (y[i][j] - row[i] - col[j] + grand) ** 2 for i in range(n) for j in range(k)
    )  # residual of the additive subject + condition model
    r = rm_anova(y)
    assert r.ss_conditions == pytest.approx(ss_c, rel=1e-12)
    assert r.ss_subjects == pytest.approx(ss_s, rel=1e-12)
    assert r.ss_error == pytest.approx(ss_e, rel=1e-12)
    assert r.f == pytest.approx((ss_c / (k - 1)) / (ss_e / ((n - 1) * (k - 1))), rel=1e-12)
    assert r.partial_eta_squared == pytest.approx(ss_c / (ss_c + ss_e), rel=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_rm_anova_f_equals_the_least_squares_model_comparison(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, k = 9, 3
    y = rng.normal(size=(n, 1)) * 2 + rng.normal(size=(1, k)) + rng.normal(size=(n, k))
    subj = np.kron(np.eye(n), np.ones((k, 1)))  # one column per subject
    cond = np.kron(np.ones((n, 1)), np.eye(k))[:, 1:]  # k - 1 treatment-coded conditions
    obs = y.ravel()

    def sse(x: np.ndarray) -> float:
        beta, *_ = np.linalg.lstsq(x, obs, rcond=None)
        return float(((obs - x @ beta) ** 2).sum())

    full, reduced = sse(np.hstack([subj, cond])), sse(subj)
    df1, df2 = k - 1, (n - 1) * (k - 1)
    f = ((reduced - full) / df1) / (full / df2)
    r = rm_anova(y)
    assert r.f == pytest.approx(f, rel=1e-9)
    assert r.p == pytest.approx(stats.f.sf(f, df1, df2), rel=1e-9)


def box_epsilon(y: np.ndarray) -> float:
    """Box's (1954) epsilon from the covariance elements (second formula, oracle)."""
    s = np.cov(y, rowvar=False)
    k = s.shape[0]
    num = k**2 * (np.mean(np.diag(s)) - s.mean()) ** 2
    den = (k - 1) * ((s**2).sum() - 2 * k * (s.mean(axis=1) ** 2).sum() + k**2 * s.mean() ** 2)
    return float(num / den)


@pytest.mark.parametrize("seed", range(5))
def test_greenhouse_geisser_epsilon_matches_box_formula(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    k = 4
    mix = rng.normal(size=(k, k))  # a non-spherical covariance
    y = rng.normal(size=(12, k)) @ mix
    r = rm_anova(y)
    assert r.epsilon_gg == pytest.approx(box_epsilon(y), rel=1e-10)
    assert 1 / (k - 1) <= r.epsilon_gg <= 1
    assert r.epsilon_gg <= r.epsilon_hf <= 1
    assert r.p_gg == pytest.approx(stats.f.sf(r.f, 3 * r.epsilon_gg, 33 * r.epsilon_gg), rel=1e-10)


def test_two_conditions_equal_the_paired_t_test() -> None:
    rng = np.random.default_rng(5)
    y = rng.normal(size=(10, 2)) + [0.0, 0.6]
    r = rm_anova(y)
    t = stats.ttest_rel(y[:, 0], y[:, 1])
    assert r.f == pytest.approx(t.statistic**2, rel=1e-10)
    assert r.p == pytest.approx(t.pvalue, rel=1e-10)
    assert r.epsilon_gg == pytest.approx(1.0, rel=1e-12)  # sphericity is automatic for k = 2


def test_rm_anova_degenerate_tables_give_no_warnings() -> None:
    # Warnings fail tests here, so these also check that no division warns.
    additive = rm_anova([[1.0, 2.0, 4.0], [3.0, 4.0, 6.0], [0.0, 1.0, 3.0]])
    assert additive.ss_error < 1e-25 and additive.f > 1e12 and additive.p < 1e-20
    flat = rm_anova(np.full((4, 3), 2.5))
    assert np.isnan(flat.f) and np.isnan(flat.p) and flat.epsilon_gg == 1.0


@pytest.mark.parametrize(
    "bad", [np.ones((1, 3)), np.ones((4, 1)), np.ones(4), [[1, np.nan], [2, 3]]]
)
def test_rm_anova_refuses_bad_tables(bad: object) -> None:
    with pytest.raises(InputError):
        rm_anova(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("confidence", [0.90, 0.95, 0.99])
def test_mean_ci_matches_scipy_t_interval(confidence: float) -> None:
    x = np.array([2.1, 3.4, 1.9, 4.4, 3.0, 2.7])
    ci = mean_ci(x, confidence)
    lo, hi = stats.t.interval(confidence, df=x.size - 1, loc=x.mean(), scale=stats.sem(x))
    assert (ci.ci_low, ci.ci_high) == (pytest.approx(lo, rel=1e-12), pytest.approx(hi, rel=1e-12))
    assert (
        ci.mean == pytest.approx(x.mean()) and ci.n == 6 and ci.sd == pytest.approx(x.std(ddof=1))
    )


def test_mean_ci_covers_the_true_mean_95_percent_of_the_time() -> None:
    rng = np.random.default_rng(11)
    draws = rng.normal(loc=3.0, scale=2.0, size=(4000, 6))
    covered = [c.ci_low <= 3.0 <= c.ci_high for c in map(mean_ci, draws)]
    assert np.mean(covered) == pytest.approx(0.95, abs=0.012)  # ~3.5 binomial sd


def test_mean_ci_needs_two_finite_values() -> None:
    with pytest.raises(InputError, match="at least 2 values"):
        mean_ci([1.0])
    with pytest.raises(InputError, match="not all finite"):
        mean_ci([1.0, np.nan])


def test_participant_means_average_each_cell() -> None:
    values = [1.0, 3.0, 10.0, 2.0, 4.0, 6.0, 7.0]
    who = ["p1", "p1", "p1", "p2", "p2", "p2", "p1"]
    cond = ["C1", "C1", "C2", "C1", "C2", "C2", "C3"]
    t = participant_means(values, who, cond, condition_order=["C1", "C2", "C3"])
    assert t.participants == ("p1", "p2") and t.conditions == ("C1", "C2", "C3")
    np.testing.assert_array_equal(t.counts, [[2, 1, 1], [1, 2, 0]])
    np.testing.assert_array_equal(t.means[0], [2.0, 10.0, 7.0])
    assert t.means[1, 0] == 2.0 and t.means[1, 1] == 5.0 and np.isnan(t.means[1, 2])


def test_missing_cells_drop_the_participant_with_a_note_or_raise() -> None:
    rng = np.random.default_rng(2)
    full = {f"p{i}": {c: rng.normal(size=4).tolist() for c in ("C1", "C2", "C3")} for i in range(6)}
    full["p3"].pop("C2")
    table = table_from_dict(full)
    c = compare_table(table)
    assert c.dropped == ("p3",)
    assert c.notes and "p3" in c.notes[0]
    assert c.table.participants == ("p0", "p1", "p2", "p4", "p5")
    hand = np.array(
        [[np.mean(full[p][k]) for k in ("C1", "C2", "C3")] for p in c.table.participants]
    )
    np.testing.assert_allclose(c.table.means, hand, rtol=1e-12)
    assert c.anova.f == pytest.approx(rm_anova(hand).f, rel=1e-12)
    assert c.summary["C2"].mean == pytest.approx(hand[:, 1].mean(), rel=1e-12)
    assert c.summary["C2"].n == 5
    with pytest.raises(InputError, match="participant 'p3' has no trial in C2"):
        compare_table(table, missing="raise")


def test_a_participant_with_no_trials_at_all_is_kept_as_missing() -> None:
    t = table_from_dict({"a": {"C1": 1.0, "C2": 2.0}, "b": {}, "c": {"C1": 2.0, "C2": 5.0}})
    assert t.participants == ("a", "b", "c")
    assert t.counts[1].sum() == 0
    assert compare_table(t).dropped == ("b",)


def test_compare_conditions_from_long_format() -> None:
    rng = np.random.default_rng(9)
    n_p, reps = 8, 4
    effect = {"C1": 1.0, "C2": 0.8, "C3": 0.75}
    who, cond, vals = [], [], []
    for p in range(n_p):
        base = rng.normal(0, 0.1)
        for c, e in effect.items():
            for _ in range(reps):
                who.append(p)
                cond.append(c)
                vals.append(e + base + rng.normal(0, 0.05))
    c = compare_conditions(vals, who, cond)
    rows = list(zip(vals, who, cond, strict=True))
    means = np.array(
        [
            [np.mean([v for v, w, k in rows if w == p and k == c]) for c in effect]
            for p in range(n_p)
        ]
    )
    assert c.dropped == () and c.notes == ()
    assert c.anova.f == pytest.approx(rm_anova(means).f, rel=1e-12)
    assert c.anova.p < 1e-3  # a 20-25 % effect with small noise is detected
    for j, k in enumerate(effect):
        expect = stats.t.interval(
            0.95, n_p - 1, loc=means[:, j].mean(), scale=stats.sem(means[:, j])
        )
        assert (c.summary[k].ci_low, c.summary[k].ci_high) == pytest.approx(expect, rel=1e-12)


def test_pairwise_paired_t_against_scipy_with_bonferroni() -> None:
    rows = BUSHTUCKER[:, :3].tolist()
    t = table_from_dict({f"p{i}": {"C1": a, "C2": b, "C3": c} for i, (a, b, c) in enumerate(rows)})
    pairs = pairwise_paired_t(t)
    assert [(p.condition_a, p.condition_b) for p in pairs] == [
        ("C1", "C2"),
        ("C1", "C3"),
        ("C2", "C3"),
    ]
    for p in pairs:
        a, b = int(p.condition_a[1]) - 1, int(p.condition_b[1]) - 1
        ref = stats.ttest_rel(BUSHTUCKER[:, a], BUSHTUCKER[:, b])
        assert p.t == pytest.approx(ref.statistic, rel=1e-12)
        assert p.p == pytest.approx(ref.pvalue, rel=1e-10)
        assert p.p_bonferroni == pytest.approx(min(1.0, 3 * ref.pvalue), rel=1e-10)
        assert p.df == 7


@pytest.mark.parametrize(
    ("args", "phrase"),
    [
        (([1.0, 2.0], ["a"], ["C1", "C2"]), "lengths differ"),
        (([1.0, np.nan], ["a", "a"], ["C1", "C2"]), "is not finite"),
        (([], [], []), "no values"),
    ],
)
def test_participant_means_refuses_bad_input(args: tuple, phrase: str) -> None:
    with pytest.raises(InputError, match=phrase):
        participant_means(*args)


def test_too_few_complete_participants_is_an_error() -> None:
    t = table_from_dict({"a": {"C1": 1.0, "C2": 2.0}, "b": {"C1": 1.0}})
    with pytest.raises(InputError, match="only 1 participant"):
        compare_table(t)
