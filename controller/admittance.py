"""Admittance controllers along the drilling axis: force in, reference velocity out.

Both controllers are batched: every argument is an array of shape (B,), one row per trial, so
the same objects run one real trial (B = 1) or a whole simulated study at once. m, b and alpha
may change every cycle.

Discrete-time convention (sample period T = 1/rate): sample n is at t = n T, and the output at
sample n already responds to the force at sample n (implicit schemes, no extra delay).

    phrilab response --m 50 --b 300 --alpha 0.85 --rate 500 --duration 2 --force 1 --json
"""

from __future__ import annotations

import numpy as np

from controller.errors import InputError
from controller.xp import VECTOR, Namespace, Value

DEFAULT_MEMORY_S = 4.0
"""Grünwald–Letnikov memory of the FOAC (with tail correction, see FractionalOrderAdmittance)."""

SUPPORTED_RATES_HZ = (500.0, 1000.0)


def check_rate(rate_hz: float) -> float:
    """The loop rate if phrilab supports it (500 or 1000 Hz), else InputError."""
    rate = float(rate_hz)
    if rate not in SUPPORTED_RATES_HZ:
        supported = ", ".join(f"{r:g}" for r in SUPPORTED_RATES_HZ)
        raise InputError(f"unsupported loop rate {rate_hz!r} Hz (supported: {supported})")
    return rate


class IntegerOrderAdmittance:
    """IOAC: Y(s) = V_ref(s) / F_int(s) = 1 / (m s + b).

    Backward Euler, m (v_n - v_{n-1}) / T + b v_n = F_n, so
    v_n = (F_n + (m/T) v_{n-1}) / (m/T + b): unconditionally stable for m, b > 0 and exact in
    steady state (v -> F/b).
    """

    def __init__(self, batch: int, rate_hz: float, xp: Namespace = VECTOR) -> None:
        self.xp = xp
        self.batch = batch
        self.rate_hz = float(rate_hz)
        self.v: Value = xp.full(batch, 0.0)

    def step(self, f_n: Value, m: Value, b: Value) -> Value:
        """One sample: force F_int (N) -> v_ref (m/s), shape (B,). Returns the internal state."""
        mr = m * self.rate_hz
        self.v = (f_n + mr * self.v) / (mr + b)
        return self.v

    def set_last(self, v_mps: Value) -> None:
        """Replace the last output by what was really commanded (anti-windup after safety)."""
        self.v = v_mps

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:
        for r in np.atleast_1d(np.arange(self.batch)[rows]):
            self.v = self.xp.put(self.v, int(r), 0.0)


class FractionalOrderAdmittance:
    """FOAC: Y(s) = V_ref(s) / F_int(s) = 1 / (m s^alpha + b), 0 < alpha <= 1.

    Grünwald–Letnikov in implicit form, D^alpha v(t_n) ~ T^-alpha sum_{j>=0} w_j v_{n-j} with
    w_0 = 1, w_j = w_{j-1} (1 - (alpha + 1)/j), so

        v_n = (F_n - m T^-alpha sum_{j=1..L} w_j v_{n-j} - m T^-alpha R_n) / (m T^-alpha + b).

    L = memory_s / T samples of history are kept. The weights sum to zero, so dropping the tail
    j > L would add a spurious damping of about m T_L^-alpha / Gamma(1 - alpha) (T_L = L T):
    about 1.2 % of b = 200 at alpha = 0.85 with a 4 s memory. The tail correction R_n replaces
    the unknown history before the memory by its oldest kept sample,
    R_n = v_{n-L} sum_{j>L} w_j = -v_{n-L} prod_{j=1..L} (1 - alpha/j), which makes the
    steady state exact (v -> F/b) for any memory; it is zero while the trial is younger than
    the memory (history starts at rest) and exactly zero at alpha = 1.

    The weights follow alpha every cycle (the variable-order GL derivative of the current order
    over the stored history). At alpha = 1 the weights are exactly (1, -1, 0, ...), so the
    output is bit-for-bit that of IntegerOrderAdmittance.

    Only the leading rows that may ever be fractional (`set_fractional`) pay for the history
    sum; the others take the alpha = 1 shortcut, which gives exactly the same numbers.
    """

    def __init__(
        self,
        batch: int,
        rate_hz: float,
        memory_s: float = DEFAULT_MEMORY_S,
        tail_correction: bool = True,
        xp: Namespace = VECTOR,
    ) -> None:
        if not (np.isfinite(memory_s) and memory_s > 0):
            raise InputError(f"FOAC memory must be positive, got {memory_s!r} s")
        self.xp = xp
        self.rate_hz = float(rate_hz)
        self.batch = batch
        self.memory = max(2, int(round(memory_s * self.rate_hz)))
        self.tail_correction = tail_correction
        n = self.memory
        # Double-length ring: the last n values are always one contiguous slice.
        self._hist = np.zeros((batch, 2 * n))
        self._pos = n - 1  # slot of the newest value
        self._j = np.arange(1, n + 1, dtype=float)
        self._alpha = np.ones(batch)
        # Weights reversed (oldest first): _w_rev[:, n - j] = w_j; tail = prod(1 - alpha/j).
        self._w_rev = np.zeros((batch, n))
        self._w_rev[:, -1] = -1.0
        self._tail = np.zeros(batch)
        self._rate_alpha: Value = xp.full(batch, self.rate_hz)  # T^-alpha = rate^alpha
        self.v: Value = xp.full(batch, 0.0)
        self._k_frac = batch  # rows [0, k) may be fractional

    def set_fractional(self, mask: np.ndarray) -> None:
        """Which rows may run with alpha < 1 (FOAC conditions); the history sum then covers
        only up to the last of them. A row found fractional later is covered anyway."""
        hits = np.flatnonzero(mask)
        self._k_frac = int(hits[-1]) + 1 if hits.size else 0

    def _update_weights(self, alpha: Value) -> None:
        xp = self.xp
        if xp.scalar:
            if alpha == self._alpha[0]:
                return
            changed = np.zeros(1, dtype=np.int64)
            alphas = np.array([alpha])
        else:
            changed = np.flatnonzero(alpha != self._alpha)
            if changed.size == 0:
                return
            alphas = np.asarray(alpha)
        self._k_frac = max(self._k_frac, int(changed[-1]) + 1)
        a = alphas[changed, None]
        w = np.cumprod(1.0 - (a + 1.0) / self._j, axis=1)
        self._w_rev[changed] = w[:, ::-1]
        self._tail[changed] = np.cumprod(1.0 - a / self._j, axis=1)[:, -1]
        self._alpha[changed] = alphas[changed]
        ra = np.power(self.rate_hz, self._alpha)
        self._rate_alpha = float(ra[0]) if xp.scalar else ra

    def _history_sum(self) -> Value:
        """sum_{j=1..L} w_j v_{n-j} + the tail correction, per row."""
        n, p = self.memory, self._pos
        window = self._hist[:, p + 1 : p + 1 + n]  # v_{n-L} ... v_{n-1}, oldest first
        k = self._k_frac
        if self.xp.scalar:
            if k == 0 or self._alpha[0] == 1.0:  # weights (-1, 0, ...), no tail: -v_{n-1}
                return -float(window[0, -1])
            # The same einsum as the batch: the same sum, bit for bit.
            total = float(np.einsum("ij,ij->i", self._w_rev, window)[0])
            if self.tail_correction:
                total -= float(self._tail[0]) * float(window[0, 0])
            return total
        # alpha = 1 rows have weights (-1, 0, 0, ...) and no tail: their sum is exactly -v_{n-1}.
        # einsum sums each row the same way whatever the batch (results are batch-invariant).
        if k == self.batch:
            hist_sum = np.einsum("ij,ij->i", self._w_rev, window)
            if self.tail_correction:
                hist_sum -= self._tail * window[:, 0]
            return hist_sum
        hist_sum = -window[:, -1]
        if k:
            part = np.einsum("ij,ij->i", self._w_rev[:k], window[:k])
            if self.tail_correction:
                part -= self._tail[:k] * window[:k, 0]
            hist_sum[:k] = part
        return hist_sum

    def step(self, f_n: Value, m: Value, b: Value, alpha: Value) -> Value:
        """One sample: force F_int (N) -> v_ref (m/s), shape (B,). Returns the internal state."""
        self._update_weights(alpha)
        mr = m * self._rate_alpha
        self.v = (f_n - mr * self._history_sum()) / (mr + b)
        self._push(self.v)
        return self.v

    def _push(self, v: Value) -> None:
        n = self.memory
        p = (self._pos + 1) % n
        self._hist[:, p] = v
        self._hist[:, p + n] = v
        self._pos = p

    def set_last(self, v_mps: Value) -> None:
        """Replace the last output by what was really commanded (anti-windup after safety)."""
        self.v = v_mps
        p, n = self._pos, self.memory
        self._hist[:, p] = v_mps
        self._hist[:, p + n] = v_mps

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:
        """Back to rest: zero history (the trial starts from standstill)."""
        self._hist[rows] = 0.0
        for r in np.atleast_1d(np.arange(self.batch)[rows]):
            self.v = self.xp.put(self.v, int(r), 0.0)


def step_response(
    m: float,
    b: float,
    alpha: float,
    rate_hz: float,
    duration_s: float,
    force_n: float = 1.0,
    memory_s: float = DEFAULT_MEMORY_S,
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity response (m/s) to a force step: F_0 = 0, F_n = force for n >= 1.

    Returns (t_s, v_mps), n = 0 .. round(duration * rate). alpha = 1 uses the IOAC.
    """
    if not (np.isfinite(m) and m > 0):
        raise InputError(f"m must be positive, got {m!r}")
    if not (np.isfinite(b) and b > 0):
        raise InputError(f"b must be positive, got {b!r}")
    if not (np.isfinite(alpha) and 0.0 < alpha <= 1.0):
        raise InputError(f"alpha must be in (0, 1], got {alpha!r}")
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration must be positive, got {duration_s!r}")
    if not np.isfinite(force_n):
        raise InputError(f"force must be finite, got {force_n!r}")
    rate = check_rate(rate_hz)
    steps = int(round(duration_s * rate))
    t = np.arange(steps + 1) / rate
    v = np.zeros(steps + 1)
    ma, ba, aa = np.array([m]), np.array([b]), np.array([alpha])
    f = np.array([float(force_n)])
    if alpha == 1.0:
        ioac = IntegerOrderAdmittance(1, rate)
        for n in range(1, steps + 1):
            v[n] = np.asarray(ioac.step(f, ma, ba))[0]
    else:
        foac = FractionalOrderAdmittance(1, rate, memory_s=memory_s)
        foac.step(np.zeros(1), ma, ba, aa)  # sample 0: F_0 = 0
        for n in range(1, steps + 1):
            v[n] = np.asarray(foac.step(f, ma, ba, aa))[0]
    return t, v
