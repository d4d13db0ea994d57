"""`phrilab bench step`: time per controller step, each call timed with perf_counter_ns.

Cases, for B = 1 (one real trial) and B = 144 (a simulated study in one batch), and for
B = 1 on Python scalars ("(scalar)": what the controller process runs, controller.xp):
IOAC; FOAC with its whole memory in use (4 s) at 500 Hz and 1 kHz, alpha constant (0.85) and
alpha changing every step; the subtask processor; the adaptation policy (C3 rows, labels
cycling so the ramps always move); safety; the rule baseline's source (the tuned RulesSource
on forces cycling through Idle, a grip and a push); the whole ControlLoop.step with the oracle
source (C3 rows for B = 1, C1/C2/C3 thirds for B = 144, truth cycling Idle/Driving/Contact),
and for B = 1 on scalars with the rules source too.

    phrilab bench step
    phrilab bench step --steps 5000 --json
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

BATCHES = (1, 144)


@dataclass(frozen=True)
class StepBenchConfig:
    steps: int = 3000  # timed calls per case
    warmup: int = 200  # untimed calls before them
    budget_s: float = 3.0  # at most this long per case (at least 50 calls)


def configure(parser: argparse.ArgumentParser) -> None:
    d = StepBenchConfig()
    parser.add_argument(
        "--steps", type=int, default=d.steps, help=f"timed calls per case ({d.steps})"
    )
    parser.add_argument(
        "--warmup",
        type=int,
        default=d.warmup,
        help=f"untimed calls before timing each case ({d.warmup})",
    )
    parser.add_argument(
        "--budget-s",
        type=float,
        default=d.budget_s,
        help=f"time limit per case, s; at least 50 calls ({d.budget_s:g})",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _time(call: Callable[[int], object], cfg: StepBenchConfig) -> list[int]:
    """Durations (ns) of call(k) for k = 0, 1, ..., after cfg.warmup untimed calls."""
    import time

    warmup = cfg.warmup
    for k in range(warmup):
        call(k)
    out: list[int] = []
    clock = time.perf_counter_ns
    deadline = clock() + int(cfg.budget_s * 1e9)
    for k in range(warmup, warmup + cfg.steps):
        t0 = clock()
        call(k)
        t1 = clock()
        out.append(t1 - t0)
        if t1 > deadline and len(out) >= 50:
            break
    return out


def _cases(batch: int, rate: float, cfg: StepBenchConfig) -> list[tuple[str, list[int]]]:
    import numpy as np

    from controller.adaptation import AdaptationPolicy
    from controller.admittance import FractionalOrderAdmittance, IntegerOrderAdmittance
    from controller.conditions import library
    from controller.loop import ControlLoop, LoopConfig
    from controller.processor import SubtaskProcessor
    from controller.safety import Safety
    from controller.sources import Observation, OracleSource, RulesSource

    rng = np.random.default_rng(0)
    f = rng.normal(0.0, 10.0, (4096, batch))
    m, b = np.full(batch, 50.0), np.full(batch, 300.0)
    out: list[tuple[str, list[int]]] = []

    def force(k: int) -> Any:
        return f[k % 4096]

    # The FOAC always weighs its whole memory window (history before the start is zeros), so
    # the cost does not depend on how much of it the warm-up has filled.
    foac = FractionalOrderAdmittance(batch, rate)
    alpha = np.full(batch, 0.85)
    out.append(("foac", _time(lambda k: foac.step(force(k), m, b, alpha), cfg)))
    foac = FractionalOrderAdmittance(batch, rate)
    alphas = 0.85 + 0.15 * (0.5 + 0.5 * np.sin(np.arange(4096) / 50.0))  # new alpha each step
    ramp = np.repeat(alphas[:, None], batch, axis=1)
    out.append(
        ("foac alpha changing", _time(lambda k: foac.step(force(k), m, b, ramp[k % 4096]), cfg))
    )

    lib = library()
    conds = (
        [lib["C3"]] * batch
        if batch == 1
        else [lib[n] for n in ("C1", "C2", "C3") for _ in range(batch // 3)]
    )
    conds += [lib["C3"]] * (batch - len(conds))
    loop = ControlLoop(LoopConfig(rate_hz=rate), conds, OracleSource(batch))
    loop.start_trials(np.arange(batch), np.full(batch, 0.1), np.full(batch, 0.3), homed=True)
    # truth: Idle 1 s, Driving 2 s, Contact 2 s, over and over (labels and ramps move)
    period = int(5 * rate)
    code = np.zeros(period, dtype=np.int8)
    code[int(rate) :] = 1
    code[int(3 * rate) :] = 2
    obs = [
        Observation(
            t_s=np.zeros(batch),
            x_m=np.full(batch, 0.1),
            v_mps=np.zeros(batch),
            f_int_n=force(k),
            f_h_n=force(k),
            truth=np.full(batch, code[k]),
        )
        for k in range(period)
    ]
    out.append(("loop", _time(lambda k: loop.step(obs[k % period]), cfg)))
    if rate != 500.0:
        return out

    # rate-independent costs, once
    grip = np.where(code == 0, 0.0, np.where(code == 1, 3.0, 30.0))
    env = np.where(code == 2, 20.0, 0.0)
    rule_obs = [
        Observation(
            t_s=np.zeros(batch),
            x_m=np.full(batch, 0.1),
            v_mps=np.full(batch, 0.02 * (code[k] == 1)),
            f_int_n=grip[k] - env[k] + 0.1 * force(k),
            f_h_n=grip[k] + 0.1 * force(k),
            truth=np.full(batch, -1),
        )
        for k in range(period)
    ]
    ioac = IntegerOrderAdmittance(batch, rate)
    out.append(("ioac", _time(lambda k: ioac.step(force(k), m, b), cfg)))
    labels = np.repeat((np.arange(4096) // 100 % 3)[:, None], batch, axis=1).astype(np.int8)
    flips = rng.random((4096, batch)) < 0.1
    noisy = np.where(flips, rng.integers(0, 3, (4096, batch)), labels).astype(np.int8)
    proc = SubtaskProcessor.for_rate(batch, rate)
    out.append(("processor", _time(lambda k: proc.step(noisy[k % 4096]), cfg)))
    policy = AdaptationPolicy([lib["C3"]] * batch, rate)
    x = np.zeros(batch)
    out.append(("adaptation", _time(lambda k: policy.step(labels[k % 4096], x), cfg)))
    rules = RulesSource(batch, rate)
    out.append(("rules", _time(lambda k: rules.update(rule_obs[k % period]), cfg)))
    safety = Safety(batch, rate)
    xs, vs, zeros = np.full(batch, 0.1), np.zeros(batch), np.zeros(batch)
    v_adm = f * 1e-3
    out.append(
        ("safety", _time(lambda k: safety.step(v_adm[k % 4096], xs, vs, force(k), zeros), cfg))
    )
    return out


def _scalar_cases(rate: float, cfg: StepBenchConfig) -> list[tuple[str, list[int]]]:
    """B = 1 on Python scalars (controller.xp.SCALAR): what the controller process runs."""
    import numpy as np

    from controller.adaptation import AdaptationPolicy
    from controller.admittance import FractionalOrderAdmittance
    from controller.conditions import library
    from controller.loop import ControlLoop, LoopConfig
    from controller.processor import SubtaskProcessor
    from controller.safety import Safety
    from controller.sources import Observation, OracleSource, RulesSource
    from controller.xp import SCALAR

    rng = np.random.default_rng(0)
    f = [float(v) for v in rng.normal(0.0, 10.0, 4096)]
    out: list[tuple[str, list[int]]] = []
    foac = FractionalOrderAdmittance(1, rate, xp=SCALAR)
    out.append(("foac (scalar)", _time(lambda k: foac.step(f[k % 4096], 50.0, 300.0, 0.85), cfg)))
    lib = library()
    loop = ControlLoop(LoopConfig(rate_hz=rate), [lib["C3"]], OracleSource(1), scalar=True)
    loop.start_trials(np.arange(1), np.full(1, 0.1), np.full(1, 0.3), homed=True)
    period = int(5 * rate)
    code = [0] * int(rate) + [1] * int(2 * rate) + [2] * (period - int(3 * rate))
    obs = [
        Observation(
            t_s=0.0, x_m=0.1, v_mps=0.0, f_int_n=f[k % 4096], f_h_n=f[k % 4096], truth=code[k]
        )
        for k in range(period)
    ]
    out.append(("loop (scalar)", _time(lambda k: loop.step(obs[k % period]), cfg)))
    # the rules on forces cycling through Idle, a 3 N grip and a 30 N push (20 N workpiece)
    grip = [(0.0, 3.0, 30.0)[c] for c in code]
    env = [(0.0, 0.0, 20.0)[c] for c in code]
    rule_obs = [
        Observation(
            t_s=0.0,
            x_m=0.1,
            v_mps=0.02 if code[k] == 1 else 0.0,
            f_int_n=grip[k] - env[k] + 0.01 * f[k % 4096],
            f_h_n=grip[k] + 0.01 * f[k % 4096],
            truth=-1,
        )
        for k in range(period)
    ]
    rules = RulesSource(1, rate)
    out.append(("rules (scalar)", _time(lambda k: rules.update(rule_obs[k % period]), cfg)))
    loop = ControlLoop(LoopConfig(rate_hz=rate), [lib["C3"]], RulesSource(1, rate), scalar=True)
    loop.start_trials(np.arange(1), np.full(1, 0.1), np.full(1, 0.3), homed=True)
    out.append(("loop rules (scalar)", _time(lambda k: loop.step(rule_obs[k % period]), cfg)))
    if rate != 500.0:
        return out
    labels = [int(v) for v in np.arange(4096) // 100 % 3]
    flips = rng.random(4096) < 0.1
    noisy = [int(v) for v in np.where(flips, rng.integers(0, 3, 4096), labels)]
    proc = SubtaskProcessor.for_rate(1, rate, xp=SCALAR)
    out.append(("processor (scalar)", _time(lambda k: proc.step(noisy[k % 4096]), cfg)))
    policy = AdaptationPolicy([lib["C3"]], rate, xp=SCALAR)
    out.append(("adaptation (scalar)", _time(lambda k: policy.step(labels[k % 4096], 0.0), cfg)))
    safety = Safety(1, rate, xp=SCALAR)
    out.append(
        (
            "safety (scalar)",
            _time(lambda k: safety.step(f[k % 4096] * 1e-3, 0.1, 0.0, f[k % 4096], 0.0), cfg),
        )
    )
    return out


def measure(cfg: StepBenchConfig) -> dict[str, Any]:
    """Every case at each batch size and rate; figures as `--json` prints them."""
    import platform

    import numpy as np

    cases = []
    for batch in BATCHES:
        for rate in (500.0, 1000.0):
            cases_here = _cases(batch, rate, cfg)
            if batch == 1:
                cases_here += _scalar_cases(rate, cfg)
            for name, ns in cases_here:
                us = np.array(ns) / 1e3
                p50, p99 = np.percentile(us, [50, 99])
                cases.append(
                    {
                        "name": name,
                        "batch": batch,
                        "rate_hz": rate,
                        "calls": len(ns),
                        "p50_us": round(float(p50), 3),
                        "p99_us": round(float(p99), 3),
                        "p50_us_per_row": round(float(p50) / batch, 6),
                    }
                )
    return {
        "cases": cases,
        "steps": cfg.steps,
        "warmup": cfg.warmup,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }


def run(args: argparse.Namespace) -> int:
    from controller.errors import InputError

    if args.steps < 1 or args.warmup < 0 or not args.budget_s > 0:
        raise InputError("--steps must be >= 1, --warmup >= 0 and --budget-s > 0")
    cfg = StepBenchConfig(steps=args.steps, warmup=args.warmup, budget_s=args.budget_s)
    result = measure(cfg)
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"time per step, us (perf_counter_ns around each call; up to {cfg.steps} calls "
        f"after {cfg.warmup} untimed)"
    )
    print(f"{'case':22}{'B':>5}{'rate':>7}{'p50':>10}{'p99':>10}{'p50/row':>10}")
    for c in result["cases"]:
        print(
            f"{c['name']:22}{c['batch']:5d}{c['rate_hz']:7g}{c['p50_us']:10.2f}"
            f"{c['p99_us']:10.2f}{c['p50_us_per_row']:10.3f}"
        )
    return 0
