"""Run simulated trials through the controller's own loop code, many at once.

Per cycle and for every row: the plant's sensors -> ControlLoop.step (subtask source ->
processor -> adaptation -> admittance -> safety -> lifecycle) -> the plant integrates the
command. Rows are independent; a row that finishes is frozen and its record ends there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from controller.conditions import Condition
from controller.loop import ControlLoop, LoopConfig
from controller.sim.plant import Plant, PlantConfig, Scene
from controller.sources import Observation, SubtaskSource
from controller.wire import PHASE, RECORD_DTYPE, TrialPhase, empty_records

SourceFactory = Callable[[int, float], SubtaskSource]
"""(batch, rate_hz) -> a subtask source for that many rows."""

_CHUNK = 1024


@dataclass
class TrialRun:
    """One simulated trial: every cycle's record and what the plant knows."""

    records: np.ndarray  # RECORD_DTYPE
    onsets_s: dict[str, float]  # true onsets: driving, contact (s, trial clock)
    outcome: str  # done, aborted, faulted
    reason: str = ""
    hole_depth_m: float = 0.0  # the deepest hole (holes only deepen), m
    extra: dict[str, float] = field(default_factory=dict)  # hole_at_target_m: at RETRACT


def run_trials(
    scenes: Sequence[Scene],
    conditions: Sequence[Condition],
    source_factory: SourceFactory,
    loop_config: LoopConfig,
    plant_config: PlantConfig | None = None,
    trial_ids: Sequence[int] | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[TrialRun]:
    """Simulate len(scenes) trials at once; scene i runs under conditions[i].

    `progress(k)` is called with k newly finished trials whenever some finish.
    """
    n = len(scenes)
    if len(conditions) != n:
        raise ValueError("one condition per scene")
    # FOAC rows first: only they pay for the fractional history sum (rows are independent,
    # so the order changes nothing in the results).
    order = sorted(range(n), key=lambda i: conditions[i].controller != "foac")
    if order != list(range(n)):
        given = list(trial_ids) if trial_ids is not None else list(range(1, n + 1))
        runs = run_trials(
            [scenes[i] for i in order],
            [conditions[i] for i in order],
            source_factory,
            loop_config,
            plant_config,
            [given[i] for i in order],
            progress,
        )
        back = [0] * n
        for pos, i in enumerate(order):
            back[i] = pos
        return [runs[back[i]] for i in range(n)]
    rate = loop_config.rate_hz
    pcfg = plant_config or PlantConfig(rate_hz=rate)
    if pcfg.rate_hz != rate:
        raise ValueError("plant and loop rates differ")
    plant = Plant(scenes, pcfg)
    loop = ControlLoop(loop_config, conditions, source_factory(n, rate))
    rows = np.arange(n)
    known = np.array([s.surface_registered for s in scenes])
    surface = np.where(known, plant.surface_m, np.nan)
    stiffness = np.array([s.stiffness_npm for s in scenes], dtype=float)
    loop.start_trials(rows, plant.x.copy(), surface, homed=True, stiffness_npm=stiffness)
    hole_at_target = np.full(n, np.nan)
    ids = np.asarray(trial_ids if trial_ids is not None else np.arange(1, n + 1), dtype=np.int64)
    max_steps = int((loop_config.trial.timeout_s + 5.0) * rate)
    dt = 1.0 / rate
    chunks: list[list[np.ndarray]] = [[] for _ in range(n)]
    buf = empty_records(n * _CHUNK).reshape(n, _CHUNK)
    buf["trial_id"] = ids[:, None]
    alive = np.ones(n, dtype=bool)
    end_step = np.full(n, -1, dtype=np.int64)
    k = 0
    t_arr = np.zeros(n)
    for step in range(max_steps):
        meas = plant.measure()
        t_arr[:] = step * dt
        obs = Observation(
            t_s=t_arr,
            x_m=meas["x_m"],
            v_mps=meas["v_mps"],
            f_int_n=meas["f_int_n"],
            f_h_n=meas["f_h_n"],
            truth=meas["truth"],
        )
        v_ref = loop.step(obs)
        col = buf[:, k]
        col["seq"] = step
        col["t_s"] = step * dt
        col["x_m"] = obs.x_m
        col["v_mps"] = obs.v_mps
        col["v_adm_mps"] = loop.v_adm
        col["v_ref_mps"] = v_ref
        col["f_int_n"] = obs.f_int_n
        col["f_h_n"] = obs.f_h_n
        col["m"] = loop.m
        col["b_nspm"] = loop.b
        col["alpha"] = loop.alpha
        col["depth_m"] = loop.depth
        col["energy_j"] = loop.safety.energy_j
        probs = loop.probs
        col["p_idle"] = probs[:, 0]
        col["p_driving"] = probs[:, 1]
        col["p_contact"] = probs[:, 2]
        col["safety_flags"] = loop.flags
        col["robot_seq"] = step
        col["raw_label"] = loop.raw
        col["label"] = loop.label
        col["truth"] = obs.truth
        col["phase"] = loop.phase
        k += 1
        first = (loop.phase >= PHASE.TARGET) & np.isnan(hole_at_target)
        if first.any():
            hole_at_target[first] = plant.hole_m[first]
        finished = alive & (loop.phase >= PHASE.DONE)
        if finished.any():
            end_step[finished] = step
        last = step == max_steps - 1
        if k == _CHUNK or finished.any() or last:
            for row in np.flatnonzero(alive):
                chunks[row].append(buf[row, :k].copy())
            if progress is not None and (finished.any() or last):
                progress(int(finished.sum()) if not last else int(alive.sum()))
            alive &= ~finished
            k = 0
        if not alive.any():
            break
        plant.advance(np.asarray(v_ref), np.asarray(loop.phase))
    runs = []
    for r in range(n):
        recs = np.concatenate(chunks[r]) if chunks[r] else np.zeros(0, RECORD_DTYPE)
        phase = TrialPhase(int(loop.xp.get(loop.phase, r)))
        outcome = {TrialPhase.DONE: "done", TrialPhase.FAULTED: "faulted"}.get(phase, "aborted")
        runs.append(
            TrialRun(
                records=recs,
                onsets_s={
                    "driving": float(plant.onset_driving_s[r]),
                    "contact": float(plant.onset_contact_s[r]),
                },
                outcome=outcome,
                reason=loop.lifecycle.reason[r] or ("timeout" if end_step[r] < 0 else ""),
                hole_depth_m=float(plant.hole_m[r]),
                extra={"hole_at_target_m": float(hole_at_target[r])},
            )
        )
    return runs
