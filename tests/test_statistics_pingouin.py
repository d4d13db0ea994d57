"""analysis.statistics against an independent implementation: pingouin's `rm_anova`
(correction=True) and `pairwise_tests` on random participant x condition tables, including
ones built to violate sphericity (very unequal condition variances and correlations)."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

from analysis.statistics import compare_table, condition_means, mean_ci, table_from_dict

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import pingouin as pg


def _long(y: np.ndarray) -> pd.DataFrame:
    n, k = y.shape
    return pd.DataFrame(
        [(f"P{i:02d}", f"C{j + 1}", float(y[i, j])) for i in range(n) for j in range(k)],
        columns=["participant", "condition", "value"],
    )


def _table(y: np.ndarray):  # -> CellTable
    n, k = y.shape
    return table_from_dict(
        {f"P{i:02d}": {f"C{j + 1}": float(y[i, j]) for j in range(k)} for i in range(n)},
        condition_order=[f"C{j + 1}" for j in range(k)],
    )


def _tables() -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(20261217)
    out = []
    for n, k in ((6, 3), (12, 3), (9, 4), (15, 5)):
        subject = rng.normal(0.0, 2.0, size=(n, 1))
        out.append((f"random {n}x{k}", subject + rng.normal(0.0, 1.0, size=(n, k))))
    # Sphericity violated: condition variances 1, 9, 36 and a strongly correlated pair.
    n = 10
    base = rng.normal(size=(n, 1))
    y = np.hstack(
        [
            base + 0.3 * rng.normal(size=(n, 1)),
            3.0 * rng.normal(size=(n, 1)),
            6.0 * base + 0.5 * rng.normal(size=(n, 1)) + 1.0,
        ]
    )
    out.append(("sphericity violated 10x3", y))
    out.append(("sphericity violated 8x4", rng.normal(size=(8, 4)) * np.array([1, 2, 5, 10])))
    return out


TABLES = _tables()


def _pingouin(df: pd.DataFrame, fn, **kw):  # quietly: pingouin uses deprecated pandas calls
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(data=df, dv="value", within="condition", subject="participant", **kw)


@pytest.mark.parametrize(("name", "y"), TABLES, ids=[t[0] for t in TABLES])
def test_rm_anova_matches_pingouin(name: str, y: np.ndarray) -> None:
    ours = compare_table(_table(y)).anova
    ref = _pingouin(_long(y), pg.rm_anova, correction=True, detailed=True).iloc[0]
    eps_hf = _pingouin(_long(y), pg.epsilon, correction="hf")
    assert ours.f == pytest.approx(ref["F"], rel=1e-9)
    assert ours.p == pytest.approx(ref["p_unc"], rel=1e-9)
    assert (ours.df1, ours.df2) == (ref["DF"], (y.shape[0] - 1) * ref["DF"])
    assert ours.epsilon_gg == pytest.approx(ref["eps"], rel=1e-9)
    assert ours.ss_conditions == pytest.approx(ref["SS"], rel=1e-9)
    assert ours.epsilon_hf == pytest.approx(min(1.0, eps_hf), rel=1e-9)
    if y.shape[1] > 2:  # pingouin reports p_GG_corr only when a correction applies
        assert ours.p_gg == pytest.approx(ref["p_GG_corr"], rel=1e-9)


def test_a_sphericity_table_is_really_aspherical() -> None:
    y = dict(TABLES)["sphericity violated 10x3"]
    spher = _pingouin(_long(y), pg.sphericity)
    assert not spher.spher and spher.pval < 0.05  # Mauchly's test rejects sphericity
    ours = compare_table(_table(y)).anova
    assert ours.epsilon_gg < 0.75 and abs(ours.p_gg - ours.p) > 1e-3  # the correction matters


@pytest.mark.parametrize(("name", "y"), TABLES, ids=[t[0] for t in TABLES])
def test_pairwise_paired_t_matches_pingouin(name: str, y: np.ndarray) -> None:
    ours = compare_table(_table(y)).pairwise
    ref = _pingouin(_long(y), pg.pairwise_tests, padjust="bonf", parametric=True)
    assert len(ours) == len(ref)
    n = y.shape[0]
    for t, (_, r) in zip(ours, ref.iterrows(), strict=True):
        assert (t.condition_a, t.condition_b) == (r["A"], r["B"])
        assert t.t == pytest.approx(r["T"], rel=1e-9)
        assert t.df == r["dof"]
        assert t.p == pytest.approx(r["p_unc"], rel=1e-9)
        assert t.p_bonferroni == pytest.approx(r["p_corr"], rel=1e-9)
        # d_z = mean(d) / sd(d) = t / sqrt(n); pingouin's own "cohen" is d_av, not d_z.
        assert t.dz == pytest.approx(r["T"] / np.sqrt(n), rel=1e-9)
        d = y[:, int(t.condition_a[1:]) - 1] - y[:, int(t.condition_b[1:]) - 1]
        assert t.dz == pytest.approx(d.mean() / d.std(ddof=1), rel=1e-12)


def test_condition_means_use_every_participant_a_condition_has() -> None:
    """A participant lacking C2 still counts in C1's and C3's means (not in the ANOVA)."""
    y = dict(TABLES)["random 6x3"]
    data = {f"P{i:02d}": {f"C{j + 1}": float(y[i, j]) for j in range(3)} for i in range(6)}
    del data["P02"]["C2"]
    table = table_from_dict(data, condition_order=["C1", "C2", "C3"])
    means = condition_means(table)
    c1, c2 = means["C1"], means["C2"]
    assert c1 is not None and c2 is not None
    assert (c1.n, c2.n) == (6, 5)
    assert c1.ci_low == pytest.approx(mean_ci(y[:, 0]).ci_low, rel=1e-12)
    assert c2.mean == pytest.approx(np.delete(y[:, 1], 2).mean(), rel=1e-12)
    comparison = compare_table(table)
    assert comparison.dropped == ("P02",) and comparison.anova.n_subjects == 5
