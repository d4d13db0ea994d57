"""The whole control chain (controller/loop.py): source fallback, parameter guard, inactive rows.

Sources that go bad are real SubtaskSource subclasses around the oracle; the references are
an IntegerOrderAdmittance run alongside and the paper's schedule numbers.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.adaptation import AdaptationPolicy
from controller.admittance import FractionalOrderAdmittance, IntegerOrderAdmittance
from controller.conditions import Condition, library
from controller.loop import ControlLoop, LoopConfig
from controller.sources import Observation, OracleSource, SubtaskSource
from controller.subtask import CONTACT, DRIVING, IDLE
from controller.wire import SafetyFlag, TrialPhase
from phrilab.cli import main

RATE = 500.0
FALLBACK = int(SafetyFlag.SOURCE_FALLBACK)


def observe(
    batch: int,
    *,
    x: float | list[float] = 0.1,
    f_int: float = 5.0,
    f_h: float = 5.0,
    truth: int | list[int] = DRIVING,
    t: float = 0.0,
) -> Observation:
    def col(value: float | list[float]) -> np.ndarray:
        return np.broadcast_to(np.asarray(value, dtype=float), (batch,)).copy()

    return Observation(
        t_s=col(t),
        x_m=col(x),
        v_mps=col(0.0),
        f_int_n=col(f_int),
        f_h_n=col(f_h),
        truth=np.broadcast_to(np.asarray(truth, dtype=np.int8), (batch,)).copy(),
    )


class Flaky(SubtaskSource):
    """The oracle, until `broken` is set; then it fails in the chosen way."""

    name = "flaky"

    def __init__(self, batch: int, mode: str) -> None:
        super().__init__(batch)
        self.inner = OracleSource(batch)
        self.mode = mode
        self.broken = np.zeros(batch, dtype=bool)

    def update(self, obs: Observation) -> None:
        if self.mode == "unknown truth":
            obs.truth[self.broken] = -1
        self.inner.update(obs)
        self.probs[:], self.raw[:], self.valid[:] = self.inner.probs, self.inner.raw, True
        self.valid &= self.inner.valid
        if not self.broken.any():
            return
        if self.mode == "raises":
            raise RuntimeError("classifier weights vanished")
        if self.mode == "nan probs":
            self.probs[self.broken] = np.nan
        if self.mode == "bad code":
            self.raw[self.broken] = 7


def make_loop(
    names: list[str], source: SubtaskSource, conditions: list[Condition] | None = None
) -> ControlLoop:
    conds = conditions or [library()[n] for n in names]
    loop = ControlLoop(LoopConfig(rate_hz=RATE), conds, source)
    n = len(conds)
    loop.start_trials(np.arange(n), np.full(n, 0.1), np.full(n, 0.3), homed=True)
    return loop


def run(loop: ControlLoop, cycles: int, **kw: object) -> list[tuple[np.ndarray, ...]]:
    out = []
    for _ in range(cycles):
        loop.step(observe(loop.batch, **kw))  # type: ignore[arg-type]
        out.append(
            (
                loop.m.copy(),
                loop.b.copy(),
                loop.alpha.copy(),
                loop.flags.copy(),
                loop.label.copy(),
                loop.v_ref.copy(),
            )
        )
    return out


@pytest.mark.parametrize("mode", ["unknown truth", "nan probs", "raises", "bad code"])
def test_invalid_source_falls_back_to_contact_parameters_ramped(mode: str) -> None:
    src = Flaky(2, mode)
    loop = make_loop(["C2", "C3"], src)
    run(loop, 600)  # Driving, label held: b_low
    assert loop.label.tolist() == [DRIVING, DRIVING]
    assert loop.b.tolist() == [200.0, 200.0] and loop.alpha.tolist() == [1.0, 1.0]
    src.broken[:] = True
    bad = run(loop, 150)
    b = np.array([r[1] for r in bad])
    alpha = np.array([r[2] for r in bad])
    assert all(int(r[3][i]) & FALLBACK for r in bad for i in range(2))
    # ramped over t_w = 200 ms (100 cycles), never stepped: 2 N s/m per cycle
    assert np.allclose(b[:100, 0], 200.0 + 2.0 * np.arange(1, 101))
    assert np.all(b[99:] == 400.0)
    assert np.allclose(alpha[:100, 1], 1.0 - 0.0015 * np.arange(1, 101))
    assert np.all(alpha[99:, 1] == 0.85) and np.all(alpha[:, 0] == 1.0)
    assert loop.phase.tolist() == [TrialPhase.DRIVING] * 2  # the lifecycle is not fooled
    assert all(r[4].tolist() == [DRIVING, DRIVING] for r in bad)  # label held by the vote
    assert np.all(loop.raw == -1)
    if mode == "raises":
        assert loop.source_errors == 150
    src.broken[:] = False
    good = run(loop, 150)
    assert not any(int(r[3][i]) & FALLBACK for r in good for i in range(2))
    assert good[0][1][0] == pytest.approx(398.0)  # ramps back to b_low
    assert loop.b.tolist() == [200.0, 200.0] and loop.alpha.tolist() == [1.0, 1.0]


def test_a_source_that_fails_its_warm_run_is_counted_and_the_loop_goes_on() -> None:
    class BadWarm(OracleSource):
        def warm(self) -> None:
            raise RuntimeError("broken")

    loop = make_loop(["C1"], BadWarm(1))
    run(loop, 10)
    loop.warm()
    loop.warm()
    assert loop.source_errors == 2
    run(loop, 10)  # and the next cycles run as before
    assert loop.source_errors == 2


def test_invalid_source_on_distance_rows_blends_toward_contact_values() -> None:
    src = Flaky(2, "unknown truth")
    loop = make_loop(["T2", "T3"], src)  # start 0.1, surface 0.3: x = 0.1 is progress 0
    run(loop, 10)
    assert loop.alpha.tolist() == [1.0, 1.0] and loop.b.tolist() == [711.0, 711.0]
    src.broken[:] = True
    bad = run(loop, 120)
    alpha_t2 = np.array([r[2][0] for r in bad])
    b_t3 = np.array([r[1][1] for r in bad])
    assert np.allclose(alpha_t2[:100], 1.0 - 0.0015 * np.arange(1, 101))  # t_w_s 0.2 s default
    assert alpha_t2[-1] == pytest.approx(0.85) and b_t3[-1] == pytest.approx(2250.0)
    assert np.max(np.abs(np.diff(b_t3))) < 16.0  # 1539 N s/m over 100 cycles, no step
    assert all(int(r[3][i]) & FALLBACK for r in bad for i in range(2))
    src.broken[:] = False
    run(loop, 100)
    assert loop.alpha[0] == pytest.approx(1.0) and loop.b[1] == pytest.approx(711.0)


class Corrupting(AdaptationPolicy):
    """The real policy, with impossible values injected on chosen cycles."""

    def __init__(self, conditions: list[Condition], rate_hz: float) -> None:
        super().__init__(conditions, rate_hz)
        self.k = 0

    def step(
        self, label: np.ndarray, x: np.ndarray, fallback: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m, b, alpha = (a.copy() for a in super().step(label, x, fallback))
        self.k += 1
        bad = {
            5: ("m", np.nan),
            6: ("b", 0.0),
            7: ("b", -3.0),
            8: ("alpha", 1.5),
            9: ("alpha", 0.0),
            10: ("m", np.inf),
            11: ("alpha", np.nan),
        }.get(self.k)
        if bad is not None:
            name, value = bad
            {"m": m, "b": b, "alpha": alpha}[name][0] = value
        return m, b, alpha


class Recording(FractionalOrderAdmittance):
    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        self.seen: list[tuple[float, float, float]] = []

    def step(self, f_n: np.ndarray, m: np.ndarray, b: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        self.seen.append((float(m[0]), float(b[0]), float(alpha[0])))
        return super().step(f_n, m, b, alpha)


def test_invalid_parameters_never_reach_the_admittance() -> None:
    conds = [library()["C3"]]
    loop = make_loop([], OracleSource(1), conds)
    loop.adaptation = Corrupting(conds, RATE)
    loop.adaptation.start_trial(np.array([0]), np.array([0.1]), np.array([0.3]))
    loop.admittance = Recording(1, RATE)
    out = run(loop, 20, truth=IDLE)
    seen = loop.admittance.seen
    assert all(m > 0 and b > 0 and 0 < a <= 1 and np.isfinite(m + b + a) for m, b, a in seen)
    assert seen[4:11] == [seen[3]] * 7  # the last valid values held
    invalid = int(SafetyFlag.PARAMETER_INVALID)
    assert [bool(int(r[3][0]) & invalid) for r in out] == [4 <= k <= 10 for k in range(20)]
    assert seen[3] == (50.0, 300.0, 1.0)


def test_active_trial_output_is_the_admittance_output() -> None:
    """C1 (fixed IOAC m 50, b 400) under a constant 10 N: v_ref is the IOAC's, bit for bit,
    for the force past the deadband while the processed label is Idle, the whole force after."""
    loop = make_loop(["C1"], OracleSource(1))
    band = loop.config.settings.force_deadband_n
    ioac = IntegerOrderAdmittance(1, RATE)
    idle = []
    for _ in range(600):
        v_ref = loop.step(observe(1, f_int=10.0, f_h=10.0))
        idle.append(loop.processor.label[0] == IDLE)
        f = 10.0 - band if idle[-1] else 10.0
        want = ioac.step(np.array([f]), np.array([50.0]), np.array([400.0]))[0]
        assert v_ref[0] == want
    assert idle[0] and not idle[-1]  # the vote turned Driving: the band no longer applies
    assert loop.flags[0] == 0 and v_ref[0] == pytest.approx(10.0 / 400.0, rel=1e-3)


def test_force_deadband_only_while_idle() -> None:
    """In Driving and Contact the loop is linear: a 0.2 N force moves the robot."""
    loop = make_loop(["C1"], OracleSource(1))
    for _ in range(600):
        v_ref = loop.step(observe(1, f_int=0.2, f_h=0.2, truth=CONTACT))
    assert loop.processor.label[0] == CONTACT
    assert v_ref[0] == pytest.approx(0.2 / 400.0, rel=1e-3)


def test_force_deadband_stops_creep_from_sensor_bias() -> None:
    """A residual bias below the band moves nothing; the band shifts larger forces by itself."""
    loop = make_loop(["C2"], OracleSource(1))
    for _ in range(500):
        v_ref = loop.step(observe(1, f_int=0.2, f_h=0.2, truth=IDLE))
        assert v_ref[0] == 0.0
    for _ in range(2000):
        v_ref = loop.step(observe(1, f_int=-3.3, f_h=-3.3, truth=IDLE))
    assert v_ref[0] == pytest.approx(-3.0 / 300.0, rel=1e-3)  # Idle b = 300


def test_no_motion_outside_an_active_trial() -> None:
    conds = [library()["C2"]] * 2
    loop = ControlLoop(LoopConfig(rate_hz=RATE), conds, OracleSource(2))
    for _ in range(50):  # no trial armed: the robot holds still whatever the force
        assert loop.step(observe(2, f_int=30.0, f_h=30.0)).tolist() == [0.0, 0.0]
    assert loop.phase.tolist() == [TrialPhase.NONE] * 2
    loop.start_trials(np.array([0, 1]), np.full(2, 0.1), np.full(2, 0.3), homed=True)
    for _ in range(200):
        loop.step(observe(2, f_int=30.0, f_h=30.0))
    assert np.all(loop.v_ref > 0.05)
    loop.lifecycle.finish(np.array([1]), TrialPhase.ABORTED, reason="operator abort")
    v = [loop.step(observe(2, f_int=30.0, f_h=30.0)).copy() for _ in range(30)]
    assert v[-1][1] == 0.0 and v[-1][0] > 0.05  # row 1 stopped (rate-limited), row 0 drives
    assert all(v[k + 1][1] <= v[k][1] for k in range(29))


def test_homing_command_outside_the_trial_proper() -> None:
    loop = ControlLoop(LoopConfig(rate_hz=RATE), [library()["C1"]], OracleSource(1))
    loop.start_trials(np.array([0]), np.array([0.05]), np.array([0.3]))  # not homed
    assert loop.phase[0] == TrialPhase.HOMING
    v = [loop.step(observe(1, x=0.05, f_int=20.0))[0] for _ in range(10)]
    dv = 4.0 / RATE  # the homing command goes through the acceleration limit
    assert v[:6] == pytest.approx([-dv * k for k in range(1, 7)])
    assert v[-1] == pytest.approx(-0.05)  # home_speed_mps, toward home (x = 0)
    loop.step(observe(1, x=0.001, f_int=0.0, truth=IDLE))
    assert loop.phase[0] == TrialPhase.ARMED


def test_estop_in_the_loop_stops_in_the_same_cycle() -> None:
    loop = make_loop(["C2"], OracleSource(1))
    run(loop, 300, f_int=20.0)
    assert loop.v_ref[0] > 0.05
    loop.safety.estop(np.array([0]))
    assert loop.step(observe(1, f_int=20.0))[0] == 0.0
    assert int(loop.flags[0]) & int(SafetyFlag.ESTOP)
    run(loop, 100, f_int=20.0)
    assert loop.v_ref[0] == 0.0 and loop.admittance.v[0] == 0.0  # no wind-up behind the stop


def test_contact_label_drives_the_lifecycle() -> None:
    loop = make_loop(["C3"], OracleSource(1))
    run(loop, 100, truth=DRIVING)
    run(loop, 600, truth=CONTACT, x=0.3)
    assert loop.phase[0] == TrialPhase.CONTACT and loop.alpha[0] == 0.85
    run(loop, 1, truth=CONTACT, x=0.306)
    assert loop.phase[0] == TrialPhase.TARGET and loop.depth[0] == pytest.approx(0.006)


# --- phrilab bench step --------------------------------------------------------------------


def test_bench_step_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "step", "--steps", "20", "--warmup", "2", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    names = {c["name"] for c in data["cases"]}
    assert {
        "ioac",
        "foac",
        "foac alpha changing",
        "processor",
        "adaptation",
        "safety",
        "loop",
        "rules",
        "rules (scalar)",
        "loop rules (scalar)",
    } <= names
    for c in data["cases"]:
        assert c["batch"] in (1, 144) and c["rate_hz"] in (500.0, 1000.0)
        assert 0 < c["p50_us"] <= c["p99_us"]
        # both rounded: p50 to 1e-3 us, per row to 1e-6 us (a 0.4845 us p50 prints 0.484)
        per_row = pytest.approx(c["p50_us"] / c["batch"], abs=0.0005 / c["batch"] + 1e-6)
        assert c["p50_us_per_row"] == per_row
    assert {(c["name"], c["batch"]) for c in data["cases"]} >= {("loop", 1), ("loop", 144)}
