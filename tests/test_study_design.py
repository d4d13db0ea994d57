"""The study design: paired studies (common random numbers), summaries as the paper's
statistics with every exclusion listed, independent draws and their effects, the controls.

Tiny studies only (the fast profile, 1-3 participants): the plumbing and the statistics are
checked against an independent computation here; docs/simulation.md has the full-size
measurements and their commands."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from analysis.study import (
    SUMMARY_KEYS,
    StudyResult,
    _scenes,
    draw_specs,
    over_draws,
    plan_study,
    preset,
    simulate_draws,
    simulate_study,
    summarize,
    trial_rows,
)
from controller.errors import InputError
from controller.wire import PHASE


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "phrilab", *args], capture_output=True, text=True, timeout=600
    )


def test_a_paired_plan_gives_every_condition_the_same_draws() -> None:
    spec = preset("paper-testing", participants=2, reps=2, paired=True)
    plan = plan_study(spec)
    scenes = dict(zip([t.trial_id for t in plan.trials], _scenes(plan, plan.trials), strict=True))
    cells: dict[tuple[int, int], list[int]] = {}
    for t in plan.trials:
        cells.setdefault((t.participant_index, t.rep), []).append(t.trial_id)
    by_id = {t.trial_id: t for t in plan.trials}
    for ids in cells.values():
        assert sorted(by_id[i].condition for i in ids) == ["C1", "C2", "C3"]
        first = by_id[ids[0]]
        for i in ids[1:]:
            assert by_id[i].seed == first.seed
            assert by_id[i].registered_stiffness_npm == first.registered_stiffness_npm
            # The intent is the same but for what the person has learnt to expect so far.
            a, b = scenes[i], scenes[ids[0]]
            assert a.seed == b.seed
            assert replace(a.intent, ff_nspm=0.0) == replace(b.intent, ff_nspm=0.0)
    assert len({by_id[ids[0]].seed for ids in cells.values()}) == len(cells)
    unpaired = plan_study(replace(spec, paired=False))
    assert len({t.seed for t in unpaired.trials}) == len(unpaired.trials)
    # The participants and the order are those of the unpaired study: only the trial draws move.
    assert unpaired.order == plan.order
    assert [p.to_dict() for p in unpaired.participants] == [p.to_dict() for p in plan.participants]


def test_paired_trials_share_their_noise() -> None:
    """The plant of a paired C1 trial and its C2 twin, held still for 0.3 s (before the hand
    reaches the handle): both F/T sensors read bit for bit the same noise, bias and drill
    vibration; unpaired, they differ."""
    from controller.sim.plant import Plant, PlantConfig

    for paired in (True, False):
        spec = preset(
            "paper-testing",
            participants=1,
            reps=1,
            profile="fast",
            conditions=("C1", "C2"),
            paired=paired,
        )
        plan = plan_study(spec)
        plant = Plant(_scenes(plan, plan.trials), PlantConfig(rate_hz=spec.rate_hz))
        f_h, f_int = [], []
        for _ in range(150):
            m = plant.measure()
            f_h.append(np.array(m["f_h_n"]))
            f_int.append(np.array(m["f_int_n"]))
            plant.advance(np.zeros(2), np.full(2, PHASE.ARMED, dtype=np.int8))
        h, i = np.array(f_h), np.array(f_int)
        assert np.std(h[:, 0]) > 0 and np.std(i[:, 0]) > 0
        assert (h[:, 0].tobytes() == h[:, 1].tobytes()) == paired
        assert (i[:, 0].tobytes() == i[:, 1].tobytes()) == paired


TINY = preset(
    "paper-testing",
    participants=3,
    reps=2,
    profile="fast",
    conditions=("C1", "C2"),
    paired=True,
    seed=5,
)
"""3 fast participants (the same person: no between-participant spread) x 2 reps of C1 and C2,
paired (12 trials)."""


@pytest.fixture(scope="module")
def tiny() -> StudyResult:
    return simulate_study(TINY, jobs=1)


@pytest.fixture(scope="module")
def tiny_unpaired() -> StudyResult:
    return simulate_study(replace(TINY, paired=False), jobs=1)


def _effort_differences(result: StudyResult) -> list[float]:
    """E_h^tot of C2 minus C1 for each participant's repetition r (J)."""
    effort = {
        (t.participant, t.rep, t.condition): r["effort_driving_j"]
        for t, r in zip(result.plan.trials, result.rows, strict=True)
    }
    return [
        effort[(p, k, "C2")] - effort[(p, k, "C1")] for p in ("P01", "P02", "P03") for k in (1, 2)
    ]


def test_pairing_reduces_the_variance_of_the_effort_difference(
    tiny: StudyResult, tiny_unpaired: StudyResult
) -> None:
    """Common random numbers: a C2 trial and its C1 twin meet the same intent and noise, so
    their difference spreads less than that of two independent trials (the same people, plan
    and order; only the trial draws differ)."""
    assert all(r["valid"] for r in tiny.rows + tiny_unpaired.rows)
    paired = np.var(_effort_differences(tiny), ddof=1)
    unpaired = np.var(_effort_differences(tiny_unpaired), ddof=1)
    assert paired < 0.5 * unpaired


def test_the_summary_is_participant_means_with_t_intervals(
    tiny: StudyResult, tmp_path: Path
) -> None:
    """Against a computation by hand from the trial metrics: a mean per participant and
    condition, then the mean over participants and scipy's t interval."""
    result = tiny
    summary = summarize(result)
    plan = result.plan
    rows = result.rows
    assert all(r["valid"] for r in rows)
    for cond in ("C1", "C2"):
        cell = summary["conditions"][cond]
        assert cell["n"] == 6 and cell["n_participants"] == 3 and cell["excluded"] == []
        for key in SUMMARY_KEYS:
            per_person = [
                np.mean(
                    [r[key] for r in rows if r["participant"] == p.code and r["condition"] == cond]
                )
                for p in plan.participants
            ]
            trials = [r[key] for r in rows if r["condition"] == cond]
            mean = float(np.mean(per_person))
            lo, hi = stats.t.interval(0.95, 2, loc=mean, scale=stats.sem(per_person))
            assert cell[key] == pytest.approx(mean, rel=1e-12)
            assert cell["ci"][key]["low"] == pytest.approx(lo, rel=1e-9)
            assert cell["ci"][key]["high"] == pytest.approx(hi, rel=1e-9)
            # Every participant has two trials per condition: the two means agree here.
            assert mean == pytest.approx(np.mean(trials), rel=1e-12)
    for key in SUMMARY_KEYS:
        c1, c2 = summary["conditions"]["C1"][key], summary["conditions"]["C2"][key]
        assert summary["effects"][key]["C2"] == pytest.approx((c2 - c1) / c1, rel=1e-12)
        assert summary["effects"][key]["C1"] == 0.0


def test_the_trial_rows_are_phrilab_analyzes(tiny: StudyResult, tmp_path: Path) -> None:
    from analysis.analyze import analyze_study
    from analysis.study import write_study

    folder = write_study(tiny, tmp_path / "s")
    analysed = analyze_study(folder, figures=False)
    assert analysed.rows == tiny.rows
    for key in ("peak_osc_amplitude_contact_boxcar_mps", "peak_osc_amplitude_steady_mps"):
        assert all(r[key] > 0 for r in analysed.rows)
    manifest = json.loads((folder / "study.json").read_text())
    assert manifest["spec"]["paired"] is True
    assert manifest["summary"]["conditions"]["C1"]["excluded"] == []


def test_excluded_trials_are_listed_with_their_reason_and_left_out(tiny: StudyResult) -> None:
    """An aborted trial and one whose Contact is cut below 1 s: both listed, the means are
    those of the other trials."""
    result = tiny
    plan, runs = result.plan, list(result.runs)
    first_c1 = {}
    for i, t in enumerate(plan.trials):
        if t.condition == "C1":
            first_c1.setdefault(t.participant, i)
    aborted, short = first_c1["P01"], first_c1["P02"]
    runs[aborted] = replace(runs[aborted], outcome="aborted", reason="operator stop")
    rec = runs[short].records.copy()
    target = int(np.flatnonzero(rec["phase"] >= PHASE.TARGET)[0])
    rec["truth"][rec["truth"] == 2] = 1
    rec["truth"][target - 200 :] = 2  # Contact 0.4 s before the target
    runs[short] = replace(runs[short], records=rec)
    changed = replace(result, runs=runs, rows=trial_rows(plan, runs))
    summary = summarize(changed)
    cell = summary["conditions"]["C1"]
    listed = {e["trial"]: e["reason"] for e in cell["excluded"]}
    assert set(listed) == {plan.trials[aborted].trial_id, plan.trials[short].trial_id}
    assert listed[plan.trials[aborted].trial_id] == "aborted: operator stop"
    assert listed[plan.trials[short].trial_id].startswith("metrics: Contact segment too short")
    assert {e["participant"] for e in cell["excluded"]} == {"P01", "P02"}
    assert cell["n"] == 4 and cell["n_participants"] == 3
    assert summary["conditions"]["C2"]["excluded"] == []
    kept = [
        (t.participant, r["effort_driving_j"])
        for i, (t, r) in enumerate(zip(plan.trials, result.rows, strict=True))
        if t.condition == "C1" and i not in (aborted, short)
    ]
    per_person = [np.mean([v for p, v in kept if p == code]) for code in ("P01", "P02", "P03")]
    assert cell["effort_driving_j"] == pytest.approx(np.mean(per_person), rel=1e-12)
    assert cell["effort_driving_j"] != pytest.approx(np.mean([v for _, v in kept]), rel=1e-6)


def test_over_draws_is_the_linear_percentile() -> None:
    values = [0.3, -0.1, 0.2, None, 0.0]
    out = over_draws(values)
    x = sorted(v for v in values if v is not None)  # -0.1, 0, 0.2, 0.3: rank (n - 1) p
    assert out["n"] == 4
    assert out["median"] == pytest.approx((x[1] + x[2]) / 2)
    assert out["low"] == pytest.approx(x[0] + 0.075 * (x[1] - x[0]))
    assert out["high"] == pytest.approx(x[2] + 0.925 * (x[3] - x[2]))
    assert over_draws([None]) == {"median": None, "low": None, "high": None, "n": 0}
    with pytest.raises(InputError, match="draws must be >= 1"):
        draw_specs(preset("paper-testing"), 0)


@pytest.mark.slow
def test_draws_are_independent_studies_and_their_effects(tmp_path: Path) -> None:
    """Two draws of a 2 x 1 study with C1, F200, FO200 over the worker pool: folders, seeds,
    draw 1 is the study itself, and the effects recomputed from the draws' trial metrics."""
    spec = preset(
        "paper-testing",
        participants=2,
        reps=1,
        profile="fast",
        conditions=("C1", "F200", "FO200"),
        paired=True,
        seed=3,
    )
    doc = simulate_draws(spec, 2, tmp_path / "d", jobs=2)
    out = tmp_path / "d"
    assert sorted(p.name for p in out.iterdir()) == [
        "draw-01",
        "draw-02",
        "draws.json",
        "effects.png",
        "effects.svg",
    ]
    assert [d["seed"] for d in doc["draws"]] == [3, 4]
    alone = summarize(simulate_study(spec, jobs=1))
    manifest = json.loads((out / "draws.json").read_text())
    assert manifest["draws"][0]["summary"] == json.loads(json.dumps(alone))
    assert manifest["document"] == json.loads(json.dumps(doc))
    changes: dict[str, dict[str, list[float]]] = {}
    for d in ("draw-01", "draw-02"):
        trials = json.loads((out / d / "study.json").read_text())["trials"]
        for key in ("effort_driving_j", "peak_osc_amplitude_contact_boxcar_mps"):
            means = {}
            for cond in ("C1", "F200", "FO200"):
                people = sorted({t["participant"] for t in trials})
                means[cond] = np.mean(
                    [
                        np.mean(
                            [
                                t["metrics"][key]
                                for t in trials
                                if t["participant"] == p and t["condition"] == cond
                            ]
                        )
                        for p in people
                    ]
                )
            for cond in ("F200", "FO200"):
                changes.setdefault(key, {}).setdefault(cond, []).append(
                    means[cond] / means["C1"] - 1.0
                )
    for key, by_cond in changes.items():
        for cond, v in by_cond.items():
            e = doc["effects"][key][cond]
            assert e["n"] == 2
            assert e["median"] == pytest.approx(np.mean(v), rel=1e-9)
            assert e["low"] == pytest.approx(min(v) + 0.025 * (max(v) - min(v)), rel=1e-9)
            assert e["high"] == pytest.approx(min(v) + 0.975 * (max(v) - min(v)), rel=1e-9)
    assert doc["effects"]["effort_driving_j"]["C1"]["median"] == 0.0


@pytest.mark.slow
def test_simulate_cli_paired_draws_json(tmp_path: Path) -> None:
    out = tmp_path / "d"
    proc = _cli(
        "simulate",
        "--participants",
        "1",
        "--reps",
        "1",
        "--profile",
        "fast",
        "--conditions",
        "C1,FO200",
        "--paired",
        "--draws",
        "2",
        "--jobs",
        "1",
        "--out",
        str(out),
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["trials"] == 4 and len(doc["draws"]) == 2
    assert set(doc["conditions"]) == {"C1", "FO200"}
    for key in ("effort_driving_j", "peak_osc_amplitude_contact_mps"):
        assert set(doc["effects"][key]["FO200"]) == {"median", "low", "high", "n"}
    assert "peak_osc_amplitude_contact_boxcar_mps" in doc["effects"]
    study = json.loads((out / "draw-02" / "study.json").read_text())
    assert study["spec"]["paired"] is True and study["spec"]["seed"] == 2


def test_simulate_cli_bad_draws_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "d"
    proc = _cli("simulate", "--draws", "0", "--out", str(out))
    assert proc.returncode == 2
    assert "draws must be >= 1" in proc.stderr
    assert not out.exists()
