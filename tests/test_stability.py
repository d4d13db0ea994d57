"""Contact-phase stability (analysis/stability.py) against independent oracles.

Oracles: Routh-Hurwitz (alpha = 1, no delay), polynomial roots after s = z^q (rational alpha,
no delay), and a time-domain simulation of the linear closed loop written here (delay line,
Grünwald-Letnikov admittance) that must grow just below b* and decay just above it.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from analysis.stability import (
    ContactLoop,
    characteristic,
    count_unstable_roots,
    critical_damping,
    is_stable,
    stability_map,
)
from controller.errors import InputError
from phrilab.cli import main

DEFAULT = ContactLoop(
    m_kg=50.0,
    alpha=0.85,
    robot_bandwidth_rad_s=60.0,
    robot_delay_s=0.01,
    human=(2.0, 20.0, 300.0),
    env=(0.0, 12000.0),
)


def _routh_b_star(m: float, a: float, m_h: float, bb: float, kk: float) -> float:
    """alpha = 1, tau = 0: Q = m s^3 + (a m + a m_h + b) s^2 + a (b + B) s + a K is Hurwitz
    iff (a m + a m_h + b)(b + B) > m K (all coefficients are positive); the larger root in b."""
    c = a * m + a * m_h
    # b^2 + (c + B) b + (c B - m K) = 0
    return (-(c + bb) + math.sqrt((c + bb) ** 2 - 4 * (c * bb - m * kk))) / 2


@pytest.mark.parametrize(
    "m, a, human, env",
    [
        (50.0, 60.0, (2.0, 20.0, 300.0), (0.0, 12000.0)),
        (10.0, 60.0, (2.0, 20.0, 300.0), (0.0, 12000.0)),
        (80.0, 30.0, (1.5, 40.0, 500.0), (30.0, 30000.0)),
        (50.0, 200.0, (0.0, 0.0, 0.0), (0.0, 100000.0)),
    ],
)
def test_ioac_without_delay_matches_routh_hurwitz(m, a, human, env) -> None:
    loop = ContactLoop(m, 1.0, a, 0.0, human, env)
    expected = _routh_b_star(m, a, human[0], human[1] + env[0], human[2] + env[1])
    result = critical_damping(loop)
    assert result.b_critical_nspm == pytest.approx(expected, rel=1e-9)
    assert result.unstable_roots_below == 2
    # At b*, Q(j w) = 0 where the odd part vanishes: m w^2 = a (b* + B).
    w = math.sqrt(a * (expected + human[1] + env[0]) / m)
    assert result.frequency_hz == pytest.approx(w / (2 * math.pi), rel=1e-7)


def _sector_root_count(loop: ContactLoop, b: float, p: int, q: int) -> int:
    """alpha = p/q, tau = 0: with s = z^q the quasi-polynomial becomes the polynomial
    z^q (z^q + a)(m z^p + b) + a (m_h z^2q + B z^q + K); the principal sheet's closed right
    half-plane is the sector |arg z| <= pi / (2 q)."""
    a = loop.robot_bandwidth_rad_s
    m_h, b_h, k_h = loop.human
    b_e, k_e = loop.env

    def mono(c: float, k: int) -> np.ndarray:  # c z^k, highest power first
        return np.concatenate([[c], np.zeros(k)])

    left = np.polymul(
        np.polymul(mono(1.0, q), np.polyadd(mono(1.0, q), [a])), np.polyadd(mono(loop.m_kg, p), [b])
    )
    right = a * np.polyadd(np.polyadd(mono(m_h, 2 * q), mono(b_h + b_e, q)), [k_h + k_e])
    roots = np.roots(np.polyadd(left, right))
    return int(np.sum(np.abs(np.angle(roots)) <= math.pi / (2 * q) + 1e-12))


@pytest.mark.parametrize("p, q", [(1, 1), (3, 4), (1, 2)])
def test_argument_principle_counts_match_polynomial_roots(p: int, q: int) -> None:
    # A stiff workpiece: without delay, the default loop is stable for every b at alpha < 1.
    loop = dataclasses.replace(DEFAULT, alpha=p / q, robot_delay_s=0.0, env=(0.0, 200000.0))
    b_grid = [0.0, 10.0, 50.0, 100.0, 200.0, 400.0, 700.0, 1000.0, 1500.0, 2500.0, 4000.0]
    ours = [count_unstable_roots(loop, b) for b in b_grid]
    oracle = [_sector_root_count(loop, b, p, q) for b in b_grid]
    assert ours == oracle
    assert max(oracle) > 0 and oracle[-1] == 0  # the sweep does cross the boundary
    # b* against bisection on the polynomial-root count.
    lo, hi = 0.0, 4000.0
    while hi - lo > 1e-7 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _sector_root_count(loop, mid, p, q) else (lo, mid)
    assert critical_damping(loop).b_critical_nspm == pytest.approx(hi, rel=1e-6)


def test_every_d_subdivision_boundary_moves_a_root_pair() -> None:
    # Light mass, low order, long delay: many crossings, the delay's high-frequency branch.
    loop = dataclasses.replace(DEFAULT, m_kg=1.0, alpha=0.5)
    result = critical_damping(loop)
    assert len(result.boundaries) > 10
    for b, _f in result.boundaries:
        below, above = (count_unstable_roots(loop, b * (1 + e)) for e in (-1e-6, 1e-6))
        assert below - above == 2
    assert count_unstable_roots(loop, 0.0) == 2 * len(result.boundaries)


def _simulate(loop: ContactLoop, b: float, h_s: float, t_s: float) -> np.ndarray:
    """Position x(t) of the linear closed loop after a 20 ms, 1 N force pulse.

    m D^alpha v_ref + b v_ref = F,   v' = a (v_ref(t - tau) - v),   x' = v,
    F = pulse - (m_h v' + B v + K x).
    D^alpha is Grünwald-Letnikov (implicit, full memory, w_0 = 1, w_j = w_{j-1}(1-(alpha+1)/j));
    v integrates the delayed reference exactly for a linear-in-time input over each step.
    """
    a, tau, alpha, m = loop.robot_bandwidth_rad_s, loop.robot_delay_s, loop.alpha, loop.m_kg
    m_h, b_h, k_h = loop.human
    b_e, k_e = loop.env
    bb, kk = b_h + b_e, k_h + k_e
    n, lag = int(round(t_s / h_s)), int(round(tau / h_s))
    assert lag >= 1
    w = np.empty(n)
    w[0] = 1.0
    for j in range(1, n):
        w[j] = w[j - 1] * (1 - (alpha + 1) / j)
    w_rev = w[:0:-1].copy()  # w_{n-1} ... w_1
    c = m * h_s**-alpha
    decay = math.exp(-a * h_s)
    vr = np.zeros(n)
    x_out = np.empty(n)
    v = x = 0.0
    for k in range(n):
        vr_del = vr[k - lag] if k >= lag else 0.0
        vr_del_next = vr[k + 1 - lag] if k + 1 >= lag else 0.0
        pulse = 1.0 if k * h_s < 0.02 else 0.0
        f = pulse - (m_h * a * (vr_del - v) + bb * v + kk * x)
        history = float(np.dot(w_rev[n - 1 - k :], vr[:k])) if k else 0.0
        vr[k] = (f - c * history) / (c + b)
        v_next = v * decay + (1 - decay) * 0.5 * (vr_del + vr_del_next)
        x += 0.5 * h_s * (v + v_next)
        v = v_next
        x_out[k] = x
    return x_out


@pytest.mark.parametrize("alpha", [1.0, 0.85])
@pytest.mark.parametrize("factor, grows", [(0.9, True), (1.1, False)])
def test_time_domain_grows_below_and_decays_above_b_star(alpha, factor, grows) -> None:
    loop = dataclasses.replace(DEFAULT, alpha=alpha)
    b_star = critical_damping(loop).b_critical_nspm
    h_s, t_s = 2e-4, 6.0
    x = _simulate(loop, factor * b_star, h_s, t_s)
    early = np.abs(x[int(1.0 / h_s) : int(2.0 / h_s)]).max()
    late = np.abs(x[int(5.0 / h_s) :]).max()
    if grows:
        assert late > 1.5 * early
    else:
        assert late < 0.7 * early
    assert is_stable(loop, factor * b_star) is not grows


def test_default_loop_values() -> None:
    foac = critical_damping(DEFAULT)
    ioac = critical_damping(dataclasses.replace(DEFAULT, alpha=1.0))
    # The paper's map puts the IOAC threshold at m = 50 kg between 250 and 300 N s/m.
    assert 250.0 < ioac.b_critical_nspm < 300.0
    assert foac.b_critical_nspm < ioac.b_critical_nspm
    assert 1.0 < foac.frequency_hz < 5.0 and 1.0 < ioac.frequency_hz < 5.0
    # The crossing is a root of Q on the axis: Q(j w*) vanishes against its own terms' size.
    for loop, r in ((DEFAULT, foac), (dataclasses.replace(DEFAULT, alpha=1.0), ioac)):
        s = np.array([2j * math.pi * r.frequency_hz])
        scale = np.abs(characteristic(loop, s, 0.0)) + np.abs(s * (s + 60.0)) * r.b_critical_nspm
        assert abs(characteristic(loop, s, r.b_critical_nspm)[0]) < 1e-9 * scale[0]


def test_map_row_agrees_with_b_star_and_foac_is_larger() -> None:
    b = np.arange(0.0, 601.0, 20.0)
    m = np.array([10.0, 30.0, 50.0, 70.0, 90.0])
    maps = {}
    for alpha in (1.0, 0.85):
        loop = dataclasses.replace(DEFAULT, alpha=alpha)
        stable = stability_map(loop, b, m)
        assert stable.shape == (m.size, b.size)
        b_star = critical_damping(loop).b_critical_nspm
        row = stable[list(m).index(50.0)]
        assert np.array_equal(row, b > b_star)
        maps[alpha] = stable
    assert np.all(maps[0.85] >= maps[1.0])  # every IOAC-stable cell is FOAC-stable
    assert maps[0.85].sum() > maps[1.0].sum()


@pytest.mark.parametrize(
    "change, field",
    [
        ({"m_kg": 0.0}, "m_kg"),
        ({"m_kg": float("nan")}, "m_kg"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.2}, "alpha"),
        ({"robot_bandwidth_rad_s": -60.0}, "robot_bandwidth_rad_s"),
        ({"robot_delay_s": -0.01}, "robot_delay_s"),
        ({"robot_delay_s": float("inf")}, "robot_delay_s"),
        ({"human": (2.0, -20.0, 300.0)}, "human.b_h"),
        ({"human": (2.0, 20.0)}, "human"),
        ({"env": (0.0, float("nan"))}, "env.k_e"),
        ({"human": (2.0, 20.0, 0.0), "env": (0.0, 0.0)}, "k_h + k_e"),
    ],
)
def test_bad_loop_raises_input_error_naming_the_field(change, field) -> None:
    with pytest.raises(InputError, match=field.replace("+", r"\+")):
        dataclasses.replace(DEFAULT, **change)


def test_critical_damping_without_a_threshold_raises() -> None:
    with pytest.raises(InputError, match="no stable damping"):
        critical_damping(DEFAULT, (0.0, 100.0))
    soft = dataclasses.replace(DEFAULT, env=(0.0, 0.0))  # human arm alone: stable for all b
    with pytest.raises(InputError, match="stable for every b"):
        critical_damping(soft)
    with pytest.raises(InputError, match="b_nspm"):
        is_stable(DEFAULT, -1.0)


def test_cli_json(capsys) -> None:
    code = main(
        [
            "stability",
            "--m",
            "50",
            "--alpha",
            "0.85",
            "--robot-bandwidth",
            "60",
            "--robot-delay",
            "0.01",
            "--human",
            "2,20,300",
            "--env",
            "0,12000",
            "--json",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["b_critical"] == pytest.approx(critical_damping(DEFAULT).b_critical_nspm)
    assert out["ioac"]["b_critical"] > out["b_critical"]
    assert out["alpha"] == 0.85 and out["m"] == 50.0 and out["frequency_hz"] > 0


def test_cli_map_writes_png(tmp_path, capsys) -> None:
    path = tmp_path / "map.png"
    code = main(["stability", "--map", str(path), "--map-points", "6"])
    assert code == 0
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "b* = 129" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--human", "2,20"], "--human"),
        (["--env", "0,abc"], "--env"),
        (["--m", "-5"], "m_kg"),
        (["--b-range", "0,100"], "no stable damping"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(argv, message, capsys) -> None:
    assert main(["stability", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and err.startswith("phrilab stability: error:")
