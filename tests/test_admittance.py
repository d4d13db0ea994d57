"""IOAC and FOAC (controller/admittance.py) against independent oracles.

Oracles: the unit-step response of 1/(m s^alpha + b), (1/b)(1 - E_alpha(-(b/m) t^alpha)), with
the Mittag-Leffler function summed here by its power series in mpmath at 120 digits (checked
against E_1 = exp and E_1/2(z) = exp(z^2) erfc(-z)); a direct full-history Grünwald-Letnikov
recursion with binomial weights from scipy; the IOAC's backward-Euler formula written out.

    .venv/bin/pytest tests/test_admittance.py -k oracle -s    # prints the measured errors
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path

import mpmath as mp
import numpy as np
import pytest
from scipy.special import binom

from controller.admittance import (
    DEFAULT_MEMORY_S,
    FractionalOrderAdmittance,
    IntegerOrderAdmittance,
    check_rate,
    step_response,
)
from controller.errors import InputError
from phrilab.cli import main

M_KG = 50.0
B_VALUES = (200.0, 300.0, 400.0)
ALPHAS = (0.5, 0.7, 0.85, 1.0)
GRID_S = tuple(k / 20 for k in range(2, 41))  # 0.1 s .. 2 s every 50 ms
DPS = 120


def _ml_coefficients(alpha: mp.mpf, z_max: float) -> list[mp.mpf]:
    """1/Gamma(alpha k + 1), k = 0.. until |z_max|^k / Gamma(alpha k + 1) < 1e-45."""
    tol = mp.mpf(10) ** -45
    out: list[mp.mpf] = []
    k = 0
    while True:
        c = mp.rgamma(alpha * k + 1)
        out.append(c)
        # Terms rise from 1 to a peak, then fall: past k = 10 a tiny term means the tail.
        if k > 10 and c * mp.mpf(z_max) ** k < tol:
            return out
        k += 1


def _ml(coefficients: list[mp.mpf], z: mp.mpf) -> mp.mpf:
    """E_alpha(z) = sum_k z^k / Gamma(alpha k + 1), Horner form."""
    s = mp.mpf(0)
    for c in reversed(coefficients):
        s = s * z + c
    return s


@cache
def _oracle(alpha: float, b: float) -> np.ndarray:
    """Exact unit-step velocity (m/s per N) on GRID_S, as floats."""
    with mp.workdps(DPS):
        a = mp.mpf(alpha)  # exact binary value of the float: never a float inside gamma()
        rate = mp.mpf(b) / M_KG
        cs = _ml_coefficients(a, float(rate) * max(GRID_S) ** alpha + 1.0)
        out = []
        for t in GRID_S:
            z = -rate * mp.mpf(t) ** a
            out.append(float((1 - _ml(cs, z)) / b))
        return np.array(out)


def test_mittag_leffler_series_matches_closed_forms() -> None:
    with mp.workdps(DPS):
        for z in (mp.mpf(-0.5), mp.mpf(-4), mp.mpf(-16)):
            e1 = _ml(_ml_coefficients(mp.mpf(1), 17.0), z)
            assert abs(e1 - mp.exp(z)) < mp.mpf(10) ** -40
        for z in (mp.mpf(-0.5), mp.mpf(-4), -8 * mp.sqrt(2)):
            e_half = _ml(_ml_coefficients(mp.mpf(0.5), 12.5), z)
            assert abs(e_half - mp.exp(z * z) * mp.erfc(-z)) < mp.mpf(10) ** -30


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
@pytest.mark.parametrize("alpha", ALPHAS)
def test_step_response_matches_mittag_leffler_oracle(alpha: float, rate_hz: float) -> None:
    worst = 0.0
    for b in B_VALUES:
        t, v = step_response(M_KG, b, alpha, rate_hz, duration_s=2.0)
        idx = np.round(np.array(GRID_S) * rate_hz).astype(int)
        assert np.allclose(t[idx], GRID_S)
        err = np.max(np.abs(v[idx] - _oracle(alpha, b))) * b  # fraction of 1/b
        worst = max(worst, err)
    print(f"alpha={alpha:g} rate={rate_hz:g} Hz: max error {100 * worst:.3f} % of 1/b")
    assert worst <= 0.01


def test_step_response_convention() -> None:
    t, v = step_response(50.0, 300.0, 1.0, 500.0, duration_s=0.01, force_n=2.0)
    assert t.shape == v.shape == (6,)
    assert t[1] == pytest.approx(0.002)
    assert v[0] == 0.0  # F_0 = 0
    assert v[1] == pytest.approx(2.0 / (50.0 * 500.0 + 300.0), rel=1e-15)  # responds to F_1


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"m": 0.0}, "m"),
        ({"m": float("nan")}, "m"),
        ({"b": -1.0}, "b"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.2}, "alpha"),
        ({"duration_s": 0.0}, "duration"),
        ({"force_n": float("inf")}, "force"),
        ({"rate_hz": 250.0}, "rate"),
        ({"memory_s": 0.0}, "memory"),
    ],
)
def test_step_response_rejects_bad_values(kwargs: dict, field: str) -> None:
    args = {"m": 50.0, "b": 300.0, "alpha": 0.85, "rate_hz": 500.0, "duration_s": 1.0}
    args.update(kwargs)
    with pytest.raises(InputError, match=field):
        step_response(**args)


def test_check_rate() -> None:
    assert check_rate(500) == 500.0
    assert check_rate(1000.0) == 1000.0
    with pytest.raises(InputError, match="2000"):
        check_rate(2000)


def _random_inputs(rng: np.random.Generator, n: int, batch: int) -> tuple[np.ndarray, ...]:
    f = rng.normal(0.0, 20.0, (n, batch))
    m = rng.uniform(20.0, 80.0, (n, batch))
    b = rng.uniform(100.0, 2500.0, (n, batch))
    return f, m, b


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_ioac_is_backward_euler(rate_hz: float) -> None:
    rng = np.random.default_rng(3)
    f, m, b = _random_inputs(rng, 300, 3)
    ioac = IntegerOrderAdmittance(3, rate_hz)
    v_prev = np.zeros(3)
    for n in range(300):
        v = ioac.step(f[n], m[n], b[n]).copy()
        # m (v_n - v_{n-1}) / T + b v_n = F_n
        residual = m[n] * (v - v_prev) * rate_hz + b[n] * v - f[n]
        assert np.all(np.abs(residual) <= 1e-9 * (np.abs(f[n]) + 1.0))
        v_prev = v


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_foac_at_alpha_one_is_ioac_bit_for_bit(rate_hz: float) -> None:
    rng = np.random.default_rng(7)
    n, batch = 2500, 4
    f, m, b = _random_inputs(rng, n, batch)
    ioac = IntegerOrderAdmittance(batch, rate_hz)
    foac = FractionalOrderAdmittance(batch, rate_hz, memory_s=1.0)  # memory wraps around
    ones = np.ones(batch)
    for k in range(n):
        vi = ioac.step(f[k], m[k], b[k])
        vf = foac.step(f[k], m[k], b[k], ones)
        assert np.array_equal(vi, vf)


def test_foac_at_alpha_one_is_ioac_in_mixed_batches() -> None:
    """Rows at alpha = 1 stay exact while other rows in the batch are fractional."""
    rng = np.random.default_rng(11)
    n, batch, rate = 800, 3, 500.0
    f, m, b = _random_inputs(rng, n, batch)
    alpha = np.array([1.0, 0.85, 1.0])
    ioac = IntegerOrderAdmittance(batch, rate)
    foac = FractionalOrderAdmittance(batch, rate)
    differs = 0
    for k in range(n):
        vi = ioac.step(f[k], m[k], b[k])
        vf = foac.step(f[k], m[k], b[k], alpha)
        assert vi[0] == vf[0] and vi[2] == vf[2]
        differs += vi[1] != vf[1]
    assert differs > n // 2  # the fractional row really is fractional


def _gl_direct(
    f: np.ndarray,
    m: np.ndarray,
    b: np.ndarray,
    alpha: np.ndarray,
    rate: float,
    clamp: float | None = None,
) -> np.ndarray:
    """Full-history implicit GL, weights (-1)^j C(alpha, j) from scipy; one row.

    v_n (m T^-alpha + b) = F_n - m T^-alpha sum_{j=1..n} w_j v_{n-j}; history starts at rest.
    With `clamp`, v_n is clipped to +-clamp after each step (the anti-windup reference).
    """
    n = len(f)
    v = np.zeros(n)
    for k in range(n):
        j = np.arange(1, k + 1)
        w = (-1.0) ** j * binom(alpha[k], j)
        hist = float(np.dot(w, v[k - j])) if k else 0.0
        mr = m[k] * rate ** alpha[k]
        v[k] = (f[k] - mr * hist) / (mr + b[k])
        if clamp is not None:
            v[k] = min(max(v[k], -clamp), clamp)
    return v


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_foac_matches_direct_grunwald_letnikov_with_changing_parameters(rate_hz: float) -> None:
    """m, b and alpha change every cycle; the memory covers the whole run (no truncation)."""
    rng = np.random.default_rng(5)
    n = 600
    f = rng.normal(0.0, 20.0, n)
    m = 50.0 + 10.0 * np.sin(np.arange(n) / 37.0)
    b = 300.0 + 100.0 * np.sin(np.arange(n) / 23.0)
    alpha = 0.85 + 0.15 * np.cos(np.arange(n) / 50.0) ** 2  # 0.85 .. 1.0
    expected = _gl_direct(f, m, b, alpha, rate_hz)
    foac = FractionalOrderAdmittance(1, rate_hz, memory_s=2.0)
    got = np.array(
        [foac.step(f[k : k + 1], m[k : k + 1], b[k : k + 1], alpha[k : k + 1])[0] for k in range(n)]
    )
    assert np.allclose(got, expected, rtol=1e-9, atol=1e-12)


def _steady_state_damping(
    foac: FractionalOrderAdmittance, m: float, b: float, alpha: float
) -> float:
    """The damping b_eff the discrete operator has at steady state: the force for which a
    constant history v is a fixed point of the recursion is b_eff v.

    The memory is filled with v (outputs replaced by set_last, as anti-windup does); one probe
    step with F = b v gives out = (F + c) / (m T^-alpha + b), linear in F, so the fixed-point
    force is F* = (m T^-alpha + b)(v - out) + b v."""
    v = 0.01
    ma, ba, aa = np.array([m]), np.array([b]), np.array([alpha])
    for _ in range(foac.memory + 5):
        foac.step(np.ones(1), ma, ba, aa)
        foac.set_last(np.array([v]))
    out = foac.step(np.array([b * v]), ma, ba, aa)[0]
    mr = m * foac.rate_hz**alpha
    return ((mr + b) * (v - out) + b * v) / v


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_foac_steady_state_is_exact_with_tail_correction(rate_hz: float) -> None:
    m, b, alpha = 50.0, 200.0, 0.85
    foac = FractionalOrderAdmittance(1, rate_hz, memory_s=DEFAULT_MEMORY_S)
    assert _steady_state_damping(foac, m, b, alpha) == pytest.approx(b, rel=1e-9)


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_foac_without_tail_correction_errs_as_the_formula_predicts(rate_hz: float) -> None:
    """Dropping the history beyond T_L adds a damping m T_L^-alpha / Gamma(1 - alpha)."""
    m, b, alpha, memory_s = 50.0, 200.0, 0.85, 4.0
    foac = FractionalOrderAdmittance(1, rate_hz, memory_s=memory_s, tail_correction=False)
    b_eff = _steady_state_damping(foac, m, b, alpha)
    spurious = m * memory_s**-alpha / math.gamma(1.0 - alpha)
    assert b_eff - b == pytest.approx(spurious, rel=0.01)
    error = 1.0 - b / b_eff  # steady state F/b_eff instead of F/b
    assert 0.011 < error < 0.013  # ~1.2 %: over the 1 % budget, hence the tail correction


LONG_GRID_S = (3.0, 4.0, 4.5, 5.0, 5.2, 5.5, 6.0, 8.0, 10.0, 12.0)


@cache
def _oracle_long(alpha: float, b: float) -> np.ndarray:
    """Exact unit-step velocity on LONG_GRID_S (beyond the 4 s memory)."""
    with mp.workdps(DPS):
        a, rate = mp.mpf(alpha), mp.mpf(b) / M_KG
        cs = _ml_coefficients(a, float(rate) * max(LONG_GRID_S) ** alpha + 1.0)
        return np.array([float((1 - _ml(cs, -rate * mp.mpf(t) ** a)) / b) for t in LONG_GRID_S])


def test_foac_beyond_the_memory_and_at_steady_state() -> None:
    """Past T_L = 4 s the tail correction stands in for the forgotten history: the response
    stays within 1 % of 1/b of the exact one (it is ~0.92 % early, near 5.2 s) and settles on
    F/b exactly; without the correction it settles ~1.2 % low (F/(b + m T_L^-alpha/G(1-a)))."""
    m, b, alpha, rate = 50.0, 200.0, 0.85, 500.0
    n = int(30 * rate)
    v = {}
    for tail in (True, False):
        foac = FractionalOrderAdmittance(1, rate, tail_correction=tail)
        ma, ba, aa = np.array([m]), np.array([b]), np.array([alpha])
        # step_response's convention: sample k of this loop is t = (k + 1) T
        v[tail] = np.array([foac.step(np.ones(1), ma, ba, aa)[0] for _ in range(n)])
    idx = np.round(np.array(LONG_GRID_S) * rate).astype(int) - 1
    err = np.abs(v[True][idx] - _oracle_long(alpha, b)) * b
    assert err.max() <= 0.01
    assert abs(1.0 - v[True][-1] * b) < 1e-9
    spurious = m * 4.0**-alpha / math.gamma(1.0 - alpha)
    assert 1.0 - v[False][-1] * b > 0.01  # still falling toward 1 - b / (b + spurious)
    assert v[False][-1] * b > b / (b + spurious)


@pytest.mark.parametrize("rate_hz", [500.0, 1000.0])
def test_alpha_ramp_under_constant_force_does_not_jump(rate_hz: float) -> None:
    """alpha 1.0 -> 0.85 linearly over 200 ms at steady state: no sample-to-sample jump."""
    m, b = np.array([50.0]), np.array([200.0])
    f = np.ones(1)
    foac = FractionalOrderAdmittance(1, rate_hz)
    n0, nr = int(3 * rate_hz), int(0.2 * rate_hz)
    v = []
    for n in range(n0 + nr + int(rate_hz)):
        a = 1.0 if n < n0 else max(0.85, 1.0 - 0.15 * (n - n0 + 1) / nr)
        v.append(foac.step(f, m, b, np.array([a]))[0])
    vv = np.array(v[n0 - 1 :])
    rel = np.abs(np.diff(vv)) / np.abs(vv[:-1])
    assert rel.max() <= 0.01
    assert foac._alpha[0] == 0.85


def test_batched_rows_equal_single_row_runs_bit_for_bit() -> None:
    rng = np.random.default_rng(1)
    batch, rate, n = 5, 500.0, 1200
    alpha0 = np.array([1.0, 0.85, 0.7, 1.0, 0.5])
    f, m, b = _random_inputs(rng, n, batch)
    fb = FractionalOrderAdmittance(batch, rate, memory_s=1.0)
    ib = IntegerOrderAdmittance(batch, rate)
    fs = [FractionalOrderAdmittance(1, rate, memory_s=1.0) for _ in range(batch)]
    is_ = [IntegerOrderAdmittance(1, rate) for _ in range(batch)]
    for k in range(n):
        a = alpha0 if k < 500 else np.clip(alpha0 - 0.001 * (k - 500), 0.3, 1.0)
        vf = fb.step(f[k], m[k], b[k], a)
        vi = ib.step(f[k], m[k], b[k])
        for r in range(batch):
            sl = slice(r, r + 1)
            assert fs[r].step(f[k, sl], m[k, sl], b[k, sl], a[sl])[0] == vf[r]
            assert is_[r].step(f[k, sl], m[k, sl], b[k, sl])[0] == vi[r]


@pytest.mark.parametrize("alpha", [1.0, 0.85])
def test_set_last_replaces_the_history_sample(alpha: float) -> None:
    """Anti-windup: with the output clamped by set_last each cycle, the next output is computed
    from the clamped history (reference: direct GL with the same clamp)."""
    rate, n, clamp = 500.0, 400, 0.002
    f = np.full(n, 5.0)
    m, b, a = np.full(n, 50.0), np.full(n, 300.0), np.full(n, alpha)
    expected = _gl_direct(f, m, b, a, rate, clamp=clamp)
    foac = FractionalOrderAdmittance(1, rate)
    ioac = IntegerOrderAdmittance(1, rate)
    got_f, got_i = [], []
    for k in range(n):
        v = foac.step(f[k : k + 1], m[k : k + 1], b[k : k + 1], a[k : k + 1])
        foac.set_last(np.clip(v, -clamp, clamp))
        got_f.append(foac.v[0])
        if alpha == 1.0:
            vi = ioac.step(f[k : k + 1], m[k : k + 1], b[k : k + 1])
            ioac.set_last(np.clip(vi, -clamp, clamp))
            got_i.append(ioac.v[0])
    assert np.allclose(got_f, expected, rtol=1e-9, atol=1e-15)
    assert expected[-1] == clamp  # the clamp really acted (unclamped F/b = 0.0167 m/s)
    if alpha == 1.0:
        assert np.array_equal(got_i, got_f)


def test_reset_rows_start_from_rest() -> None:
    rng = np.random.default_rng(2)
    batch, rate = 3, 500.0
    f, m, b = _random_inputs(rng, 300, batch)
    alpha = np.array([0.85, 0.85, 1.0])
    foac = FractionalOrderAdmittance(batch, rate)
    ioac = IntegerOrderAdmittance(batch, rate)
    for k in range(200):
        foac.step(f[k], m[k], b[k], alpha)
        ioac.step(f[k], m[k], b[k])
    rows = np.array([0, 2])
    foac.reset(rows)
    ioac.reset(rows)
    assert np.all(foac.v[rows] == 0.0) and foac.v[1] != 0.0
    fresh_f = FractionalOrderAdmittance(batch, rate)
    fresh_i = IntegerOrderAdmittance(batch, rate)
    for k in range(200, 300):
        vf = foac.step(f[k], m[k], b[k], alpha)
        vi = ioac.step(f[k], m[k], b[k])
        assert np.array_equal(vf[rows], fresh_f.step(f[k], m[k], b[k], alpha)[rows])
        assert np.array_equal(vi[rows], fresh_i.step(f[k], m[k], b[k])[rows])


def test_foac_rejects_bad_memory() -> None:
    with pytest.raises(InputError, match="memory"):
        FractionalOrderAdmittance(1, 500.0, memory_s=0.0)
    assert FractionalOrderAdmittance(1, 500.0, memory_s=4.0).memory == 2000
    assert FractionalOrderAdmittance(1, 1000.0, memory_s=4.0).memory == 4000


# --- phrilab response -----------------------------------------------------------------------


def test_cli_response_json_is_the_step_response(capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "response",
        "--m",
        "50",
        "--b",
        "300",
        "--alpha",
        "0.85",
        "--rate",
        "500",
        "--duration",
        "2",
        "--force",
        "1",
        "--json",
    ]
    assert main(argv) == 0
    data = json.loads(capsys.readouterr().out)
    t, v = step_response(50.0, 300.0, 0.85, 500.0, 2.0)
    assert data["t"] == t.tolist() and data["v"] == v.tolist()
    idx = np.round(np.array(GRID_S) * 500).astype(int)
    assert np.allclose(np.array(data["v"])[idx], _oracle(0.85, 300.0), atol=0.01 / 300.0)


def test_cli_response_table_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "v.png"
    assert (
        main(
            [
                "response",
                "--alpha",
                "1",
                "--b",
                "400",
                "--force",
                "4",
                "--duration",
                "1",
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert len(rows) == 10
    assert rows[-1].split()[0] == "1.000"
    assert "steady state F/b = 0.01 m/s" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "extra, field",
    [
        (["--m", "0"], "m must be positive"),
        (["--alpha", "1.5"], "alpha"),
        (["--rate", "300"], "rate"),
        (["--memory", "-1"], "memory"),
        (["--rows", "0"], "--rows"),
    ],
)
def test_cli_response_bad_values_exit_2(
    extra: list[str], field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["response", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("phrilab response: error:") and field in err[0]
