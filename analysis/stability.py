"""Stability of the Contact phase: critical damping b* and the stability map (paper Sec. 3.2).

The Contact-phase loop (robot velocity loop G, admittance Y, human arm Z_h, workpiece Z_env):

    1 + G(s) Y(s) (Z_h(s) + Z_env(s)) = 0,
    G(s) = a e^{-tau s} / (s + a),   Y(s) = 1 / (m s^alpha + b),
    Z_h(s) = m_h s + b_h + k_h / s,  Z_env(s) = b_e + k_e / s.

Multiplying by s (s + a) (m s^alpha + b) gives the characteristic quasi-polynomial

    Q(s) = s (s + a) (m s^alpha + b) + a e^{-tau s} (m_h s^2 + B s + K),  B = b_h + b_e,
                                                                         K = k_h + k_e,

whose zeros in Re s >= 0 (principal branch of s^alpha) are the loop's unstable roots. Q is of
retarded type (the delayed term has degree 2 < 2 + alpha), so no roots come from infinity.

Two methods, used together (see docs/stability.md):
  * argument principle: N = (2 + alpha)/2 - Delta_{0..inf} arg Q(jw) / pi, the phase change
    taken on an adaptively refined grid and the tail beyond the last sample bounded exactly;
  * D-subdivision: Q(jw) = 0 iff b = -(m (jw)^alpha + G(jw) Z(jw)) is real, so the candidate
    boundaries are the b at the zeros of Im(m (jw)^alpha + G(jw) Z(jw)).

    phrilab stability --m 50 --alpha 0.85 --robot-bandwidth 60 --robot-delay 0.01 \\
        --human 2,20,300 --env 0,12000 --json
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from controller.errors import InputError

DEFAULT_B_RANGE_NSPM = (0.0, 5000.0)
"""Damping search range of critical_damping (N s/m)."""

_MAX_STEP_RAD = math.pi / 4
"""Largest phase change allowed between two frequency samples (refined until below)."""

_TAIL_DELTA = 0.5
"""Beyond w_tail, |a e^{-tau s} P(s) / Q0(s)| < this bound: no winding left to sample."""

_MAX_REFINE = 48
_MAX_POINTS = 2_000_000


@dataclass(frozen=True)
class ContactLoop:
    """The Contact-phase closed loop, everything but the admittance damping b.

    m_kg: admittance mass m (kg, > 0); alpha: fractional order (0 < alpha <= 1, 1 is the IOAC);
    robot_bandwidth_rad_s: a of G(s) = a e^{-tau s}/(s + a) (rad/s, > 0);
    robot_delay_s: tau (s, >= 0); human: (m_h kg, b_h N s/m, k_h N/m);
    env: (b_e N s/m, k_e N/m). All impedance parameters are >= 0 and k_h + k_e > 0.
    """

    m_kg: float
    alpha: float
    robot_bandwidth_rad_s: float = 60.0
    robot_delay_s: float = 0.01
    human: tuple[float, float, float] = (2.0, 20.0, 300.0)
    env: tuple[float, float] = (0.0, 12000.0)

    def __post_init__(self) -> None:
        m = _finite("m_kg", self.m_kg)
        if m <= 0:
            raise InputError(f"m_kg must be > 0 (got {self.m_kg!r})")
        alpha = _finite("alpha", self.alpha)
        if not 0.0 < alpha <= 1.0:
            raise InputError(f"alpha must be in (0, 1] (got {self.alpha!r})")
        a = _finite("robot_bandwidth_rad_s", self.robot_bandwidth_rad_s)
        if a <= 0:
            raise InputError(f"robot_bandwidth_rad_s must be > 0 (got {a!r})")
        tau = _nonneg("robot_delay_s", self.robot_delay_s)
        human = _tuple("human", self.human, ("m_h", "b_h", "k_h"))
        env = _tuple("env", self.env, ("b_e", "k_e"))
        if human[2] + env[1] <= 0:
            raise InputError(
                "k_h + k_e must be > 0: without stiffness the Contact loop has a pole at s = 0"
            )
        for name, value in (
            ("m_kg", m),
            ("alpha", alpha),
            ("robot_bandwidth_rad_s", a),
            ("robot_delay_s", tau),
            ("human", human),
            ("env", env),
        ):
            object.__setattr__(self, name, value)

    @property
    def human_arm_env(self) -> tuple[float, float, float]:
        """(m_h, B, K) of Z_h + Z_env = m_h s + B + K/s (kg, N s/m, N/m)."""
        m_h, b_h, k_h = self.human
        b_e, k_e = self.env
        return m_h, b_h + b_e, k_h + k_e


@dataclass(frozen=True)
class CriticalDamping:
    """Result of critical_damping.

    b_critical_nspm: b* (N s/m), the loop is stable for b* < b <= b_hi of the search range;
    frequency_hz: where the roots cross the imaginary axis at b = b*;
    boundaries: every D-subdivision crossing (b N s/m, f Hz) in the search range, by b;
    stable_intervals_nspm: every stable (lo, hi) damping interval in the search range;
    unstable_roots_below: closed right-half-plane roots just below b*.
    """

    b_critical_nspm: float
    frequency_hz: float
    boundaries: tuple[tuple[float, float], ...]
    stable_intervals_nspm: tuple[tuple[float, float], ...]
    unstable_roots_below: int


def characteristic(loop: ContactLoop, s: np.ndarray, b_nspm: float) -> np.ndarray:
    """Q(s) = s (s + a)(m s^alpha + b) + a e^{-tau s}(m_h s^2 + B s + K), principal branch.

    s: complex array (any shape), b_nspm: damping b (N s/m). Used by the tests and for checks.
    """
    s = np.asarray(s, dtype=complex)
    a, tau = loop.robot_bandwidth_rad_s, loop.robot_delay_s
    m_h, bb, kk = loop.human_arm_env
    s_alpha = np.where(s == 0, 0.0, np.exp(loop.alpha * np.log(np.where(s == 0, 1.0, s))))
    return s * (s + a) * (loop.m_kg * s_alpha + b_nspm) + a * np.exp(-tau * s) * (
        m_h * s**2 + bb * s + kk
    )


def count_unstable_roots(loop: ContactLoop, b_nspm: float) -> int:
    """Number of roots of Q in the closed right half-plane at damping b (N s/m), by the
    argument principle. InputError if b is negative or (numerically) on the boundary."""
    return int(_count_unstable(loop, np.array([_nonneg("b_nspm", b_nspm)]))[0])


def is_stable(loop: ContactLoop, b_nspm: float) -> bool:
    """True if the Contact loop has no root in Re s >= 0 at damping b (N s/m)."""
    return count_unstable_roots(loop, b_nspm) == 0


def critical_damping(
    loop: ContactLoop, b_range_nspm: tuple[float, float] = DEFAULT_B_RANGE_NSPM
) -> CriticalDamping:
    """b*: the damping (N s/m) above which the loop is stable up to b_range_nspm[1].

    D-subdivision gives the candidate boundaries in the range; the argument principle counts
    the unstable roots inside each interval between them. InputError if the top of the range
    is unstable (no stable damping) or the loop is stable over the whole range (no b*).
    """
    b_lo, b_hi = (_nonneg("b_range_nspm", v) for v in b_range_nspm)
    if not b_lo < b_hi:
        raise InputError(f"b_range_nspm must be (lo, hi) with lo < hi (got {b_range_nspm!r})")
    grid_factor = 1
    for _attempt in range(3):
        crossings = _d_subdivision(loop, b_lo, b_hi, grid_factor)
        edges = [b_lo] + sorted({b for b, _ in crossings}) + [b_hi]
        mids = np.array([(lo + hi) / 2 for lo, hi in zip(edges[:-1], edges[1:], strict=True)])
        counts = _count_unstable(loop, mids)
        if counts[-1] != 0:
            raise InputError(
                f"no stable damping in b = [{b_lo:g}, {b_hi:g}] N s/m for m = {loop.m_kg:g} kg, "
                f"alpha = {loop.alpha:g} ({int(counts[-1])} unstable roots at b = {b_hi:g})"
            )
        top = len(counts) - 1
        while top > 0 and counts[top - 1] == 0:
            top -= 1
        if top == 0:
            raise InputError(
                f"the loop is stable for every b in [{b_lo:g}, {b_hi:g}] N s/m "
                f"(m = {loop.m_kg:g} kg, alpha = {loop.alpha:g}): no critical damping"
            )
        b_star = edges[top]
        # A missed boundary shows as an unstable point above b*: refine the D-grid and redo.
        probe = b_star + (b_hi - b_star) * np.linspace(1e-6, 1.0, 33)
        if np.all(_count_unstable(loop, probe) == 0):
            break
        grid_factor *= 4
    else:
        raise InputError("D-subdivision and the argument principle disagree above b*")
    f_hz = min((w for b, w in crossings if b == b_star), key=lambda w: w) / (2 * math.pi)
    stable = tuple((edges[i], edges[i + 1]) for i in range(len(counts)) if counts[i] == 0)
    return CriticalDamping(
        b_critical_nspm=float(b_star),
        frequency_hz=float(f_hz),
        boundaries=tuple((b, w / (2 * math.pi)) for b, w in sorted(crossings)),
        stable_intervals_nspm=_merge(stable),
        unstable_roots_below=int(counts[top - 1]),
    )


def stability_map(
    loop: ContactLoop,
    b_values: Sequence[float] | np.ndarray,
    m_values: Sequence[float] | np.ndarray,
) -> np.ndarray:
    """Stable (True) over the grid: bool array shape (len(m_values), len(b_values)).

    Each cell is decided by the argument principle on its own (no D-subdivision), with loop.m_kg
    replaced by the row's m (kg) and b (N s/m) taken from b_values.
    """
    b = np.array([_nonneg("b_values", v) for v in np.ravel(b_values)])
    rows = [
        _count_unstable(dataclasses.replace(loop, m_kg=float(m)), b) == 0
        for m in np.ravel(m_values)
    ]
    return np.array(rows, dtype=bool).reshape(len(rows), len(b))


def critical_damping_curve(
    loop: ContactLoop,
    m_values: Sequence[float] | np.ndarray,
    b_range_nspm: tuple[float, float] = DEFAULT_B_RANGE_NSPM,
) -> np.ndarray:
    """b* (N s/m) for each m (kg), NaN where critical_damping finds none; shape (len(m),)."""
    out = []
    for m in np.ravel(m_values):
        try:
            r = critical_damping(dataclasses.replace(loop, m_kg=float(m)), b_range_nspm)
            out.append(r.b_critical_nspm)
        except InputError:
            out.append(math.nan)
    return np.array(out)


def plot_stability_map(
    loop: ContactLoop,
    b_values: Sequence[float] | np.ndarray,
    m_values: Sequence[float] | np.ndarray,
    path: str,
) -> None:
    """Draw the paper's stability map to an image file: IOAC (alpha = 1) on the left, FOAC
    (loop.alpha) on the right; b (N s/m) on x, m (kg) on y, stable cells coloured, b* marked.
    """
    # Agg canvas directly: no GUI backend, no change to the global pyplot state.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure

    b = np.ravel(np.asarray(b_values, dtype=float))
    m = np.ravel(np.asarray(m_values, dtype=float))
    b_range = (float(b.min()), float(b.max()))
    fig = Figure(figsize=(10.0, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, alpha, colour in zip(axes, (1.0, loop.alpha), ("#4c8bd6", "#e08a3c"), strict=True):
        case = dataclasses.replace(loop, alpha=alpha)
        stable = stability_map(case, b, m)
        ax.pcolormesh(
            b,
            m,
            stable.astype(float),
            shading="nearest",
            cmap=ListedColormap(["white", colour]),
            vmin=0.0,
            vmax=1.0,
        )
        b_star = critical_damping_curve(case, m, b_range)
        ax.plot(b_star, m, "k-", lw=1.5, label="b*")
        if m.min() <= loop.m_kg <= m.max():
            b0 = critical_damping_curve(case, [loop.m_kg], b_range)[0]
            if np.isfinite(b0):
                ax.plot(
                    [b0],
                    [loop.m_kg],
                    "ko",
                    ms=5,
                    label=f"b* = {b0:.0f} N s/m at m = {loop.m_kg:g} kg",
                )
        name = "IOAC" if alpha == 1.0 else "FOAC"
        ax.set_title(f"{name} (alpha = {alpha:.2f})")
        ax.set_xlabel("b [N s/m]")
        ax.legend(loc="lower right")
    axes[0].set_ylabel("m [kg]")
    m_h, b_h, k_h = loop.human
    b_e, k_e = loop.env
    fig.suptitle(
        "Contact-phase stability map (coloured: stable)\n"
        f"a = {loop.robot_bandwidth_rad_s:g} rad/s, tau = {loop.robot_delay_s * 1000:g} ms, "
        f"(m_h, b_h, k_h) = ({m_h:g}, {b_h:g}, {k_h:g}), (b_e, k_e) = ({b_e:g}, {k_e:g})",
        fontsize=11,
    )
    fig.savefig(path, dpi=120)


# ---- internals --------------------------------------------------------------------------


def _finite(name: str, value: object) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number (got {value!r})") from None
    if not math.isfinite(x):
        raise InputError(f"{name} must be finite (got {value!r})")
    return x


def _nonneg(name: str, value: object) -> float:
    x = _finite(name, value)
    if x < 0:
        raise InputError(f"{name} must be >= 0 (got {value!r})")
    return x


def _tuple(name: str, value: object, parts: tuple[str, ...]) -> tuple[float, ...]:
    if not isinstance(value, tuple | list | np.ndarray):
        raise InputError(f"{name} must be ({', '.join(parts)}) (got {value!r})")
    items = tuple(value)
    if len(items) != len(parts):
        raise InputError(
            f"{name} must be ({', '.join(parts)}): {len(parts)} numbers (got {len(items)})"
        )
    return tuple(_nonneg(f"{name}.{p}", v) for p, v in zip(parts, items, strict=True))


def _merge(intervals: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
    out: list[tuple[float, float]] = []
    for lo, hi in intervals:
        if out and out[-1][1] == lo:
            out[-1] = (out[-1][0], hi)
        else:
            out.append((lo, hi))
    return tuple(out)


def _parts(loop: ContactLoop, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q(jw) = A(w) + b C(w): A = s (s + a) m s^alpha + a e^{-tau s} P(s), C = s (s + a)."""
    a, tau = loop.robot_bandwidth_rad_s, loop.robot_delay_s
    m_h, bb, kk = loop.human_arm_env
    s = 1j * w
    s_alpha = w**loop.alpha * np.exp(0.5j * math.pi * loop.alpha)  # principal branch, w >= 0
    c = s * (s + a)
    return c * loop.m_kg * s_alpha + a * np.exp(-tau * s) * (m_h * s**2 + bb * s + kk), c


def _tail_frequency(loop: ContactLoop, b_min: float) -> float:
    """w (rad/s) beyond which |a e^{-tau s} P(s) / Q0(s)| < _TAIL_DELTA on s = jw, b >= b_min.

    Q0 = s (s + a)(m s^alpha + b) and |m (jw)^alpha + b|^2 >= m^2 w^(2 alpha) + b^2 (the angle
    between the two terms is below pi/2), so the ratio is at most the decreasing bound
    a (m_h + B/w + K/w^2) / sqrt(m^2 w^(2 alpha) + b^2).
    """
    a = loop.robot_bandwidth_rad_s
    m_h, bb, kk = loop.human_arm_env

    def bound(w: float) -> float:
        return a * (m_h + bb / w + kk / w**2) / math.hypot(loop.m_kg * w**loop.alpha, b_min)

    w = max(a, 1.0)
    while bound(w) >= _TAIL_DELTA:
        w *= 2.0
        if w > 1e12:
            raise InputError(
                f"alpha = {loop.alpha:g} is too small for m = {loop.m_kg:g} kg and "
                f"b >= {b_min:g} N s/m: the admittance never dominates the delayed human-arm "
                "term at reachable frequencies"
            )
    return w


def _initial_grid(loop: ContactLoop, w_tail: float, factor: int = 1) -> np.ndarray:
    """0, a log grid (60 per decade) for the rational part, and steps of 0.2/tau rad/s so
    the delay e^{-jw tau} turns at most 0.2 rad between samples."""
    n_log = int(60 * factor * max(math.log10(w_tail / 1e-3), 1.0))
    parts = [np.zeros(1), np.geomspace(1e-3, w_tail, n_log)]
    if loop.robot_delay_s > 0:
        step = 0.2 / (loop.robot_delay_s * factor)
        n_lin = int(w_tail / step) + 2
        if n_lin > _MAX_POINTS:
            raise InputError(
                f"robot_delay_s = {loop.robot_delay_s:g} s with alpha = {loop.alpha:g}, "
                f"m = {loop.m_kg:g} kg needs {n_lin} frequency samples up to {w_tail:.3g} rad/s "
                "(where the admittance first dominates the delayed term): too many; "
                "raise the lowest damping, alpha or m"
            )
        parts.append(np.linspace(0.0, w_tail, n_lin))
    return np.unique(np.concatenate(parts))


def _winding(loop: ContactLoop, b: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N estimate per b, per-interval max |phase step| over b). N is real; integer if exact."""
    a_part, c_part = _parts(loop, w)
    q = a_part[None, :] + b[:, None] * c_part[None, :]
    steps = np.angle(q[:, 1:] / q[:, :-1])
    delta = steps.sum(axis=1)
    # Tail w_tail..inf: Q = Q0 (1 + d), |d| < 1/2, so arg(1 + d) -> 0 without winding and
    # arg Q0 -> (2 + alpha) pi / 2 through its three continuous factors.
    w1, alpha = w[-1], loop.alpha
    ma = loop.m_kg * w1**alpha
    phi0 = (
        0.5 * math.pi
        + math.atan2(w1, loop.robot_bandwidth_rad_s)
        + np.arctan2(ma * math.sin(0.5 * math.pi * alpha), b + ma * math.cos(0.5 * math.pi * alpha))
    )
    q0 = b * c_part[-1] + c_part[-1] * loop.m_kg * w1**alpha * np.exp(0.5j * math.pi * alpha)
    tail = (0.5 * (2 + alpha) * math.pi - phi0) - np.angle(q[:, -1] / q0)
    n = 0.5 * (2 + alpha) - (delta + tail) / math.pi
    return n, np.abs(steps).max(axis=0)


def _refine(loop: ContactLoop, b: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Insert midpoints where any row turns more than _MAX_STEP_RAD; returns (N, grid)."""
    for _ in range(_MAX_REFINE):
        n, step = _winding(loop, b, w)
        bad = np.nonzero(step > _MAX_STEP_RAD)[0]
        if bad.size == 0:
            return n, w
        w = np.sort(np.concatenate([w, 0.5 * (w[bad] + w[bad + 1])]))
        if w.size > _MAX_POINTS:
            break
    raise InputError(
        f"a root lies on the imaginary axis for some b in [{b.min():g}, {b.max():g}] N s/m: "
        "the damping is on the stability boundary"
    )


def _count_unstable(loop: ContactLoop, b: np.ndarray) -> np.ndarray:
    """Closed right-half-plane root counts of Q for each b (N s/m); shape of b, int.

    The count is computed on a refined grid and again on that grid with every interval halved;
    both must agree and be integers, else the grid is refined further.
    """
    b = np.asarray(b, dtype=float)
    w = _initial_grid(loop, _tail_frequency(loop, float(b.min())))
    n, w = _refine(loop, b, w)
    for _ in range(4):
        w2 = np.sort(np.concatenate([w, 0.5 * (w[1:] + w[:-1])]))
        n2, w2 = _refine(loop, b, w2)
        k = np.rint(n2)
        if np.all(np.abs(n2 - k) < 1e-6) and np.array_equal(np.rint(n), k):
            return k.astype(int)
        n, w = n2, w2
    raise InputError("argument-principle count did not converge (is the damping on a boundary?)")


def _d_subdivision(
    loop: ContactLoop, b_lo: float, b_hi: float, factor: int
) -> list[tuple[float, float]]:
    """(b, w) pairs with Q(jw; b) = 0, b in (b_lo, b_hi): zeros of Im h(w), b = -Re h(w),
    h(w) = m (jw)^alpha + G(jw) Z(jw) = A(w) / C(w). No crossing exists beyond w_tail."""
    w = _initial_grid(loop, _tail_frequency(loop, b_lo), 4 * factor)[1:]  # w > 0: C(0) = 0

    def h(x: np.ndarray) -> np.ndarray:
        a_part, c_part = _parts(loop, x)
        return a_part / c_part

    im = h(w).imag
    out = []
    for i in np.nonzero(np.signbit(im[:-1]) != np.signbit(im[1:]))[0]:
        wk = brentq(
            lambda x: float(h(np.array([x]))[0].imag), w[i], w[i + 1], xtol=1e-12, rtol=1e-14
        )
        bk = float(-h(np.array([wk]))[0].real)
        if b_lo < bk < b_hi:
            out.append((bk, float(wk)))
    return out
