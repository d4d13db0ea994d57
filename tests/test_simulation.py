"""The simulated plant and whole simulated studies: determinism, batching, files, bad input,
the calibration targets and the paper's effects."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from analysis.calibration import contact_growth, plant_contact_loop
from analysis.metrics import file_metrics, signals_from_records, signals_metrics
from analysis.stability import critical_damping
from analysis.study import (
    plan_study,
    preset,
    simulate_planned,
    simulate_study,
    summarize,
    write_study,
)
from controller.errors import InputError
from controller.sim.material import PRESETS, load_material
from controller.sim.participant import DRIVE_ONSET_N, draw_participant
from controller.trialfile import read_trial
from controller.wire import PHASE


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "phrilab", *args], capture_output=True, text=True, timeout=300
    )


def test_batched_trials_equal_trials_run_alone() -> None:
    spec = preset("paper-testing", participants=2, reps=1, profile="fast", seed=3)
    plan = plan_study(spec)
    together = simulate_planned(plan, plan.trials)
    for trial, batched in zip(plan.trials, together, strict=True):
        alone = simulate_planned(plan, [trial])[0]
        assert alone.records.tobytes() == batched.records.tobytes()
        assert alone.onsets_s == batched.onsets_s


def test_worker_processes_give_the_same_study() -> None:
    spec = preset("paper-testing", participants=2, reps=1, profile="fast", seed=4)
    one = simulate_study(spec, jobs=1)
    two = simulate_study(spec, jobs=2)
    for a, b in zip(one.runs, two.runs, strict=True):
        assert a.records.tobytes() == b.records.tobytes()


def test_same_seed_same_participants_and_new_people_per_population() -> None:
    a = plan_study(preset("paper-testing", seed=9))
    b = plan_study(preset("paper-testing", seed=9))
    train = plan_study(preset("paper-training", seed=9))
    assert [p.to_dict() for p in a.participants] == [p.to_dict() for p in b.participants]
    assert a.order == b.order
    assert sorted(a.order) == sorted(["C1", "C2", "C3"] * 4)
    assert a.participants[0].to_dict() != train.participants[0].to_dict()


def test_study_folder_round_trip_and_never_overwritten(tmp_path: Path) -> None:
    spec = preset("paper-testing", participants=1, reps=1, profile="fast")
    result = simulate_study(spec, jobs=1)
    out = write_study(result, tmp_path / "study")
    manifest = json.loads((out / "study.json").read_text())
    assert manifest["summary"]["trials"] == 3
    assert len(manifest["trials"]) == 3
    for entry, run in zip(manifest["trials"], result.runs, strict=True):
        trial = read_trial(out / entry["file"])
        assert trial.finished
        assert trial.records.tobytes() == run.records.tobytes()
        assert trial.metadata["condition"]["name"] == entry["condition"]
        assert trial.metadata["participant_params"]["k_h_npm"] > 0
        # `phrilab metrics` reads the project's own trial files, with the same result.
        via_file = file_metrics(out / entry["file"]).to_dict()
        direct = signals_metrics(signals_from_records(run.records)).to_dict()
        assert via_file == direct
    with pytest.raises(InputError, match="not empty"):
        write_study(result, out)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--preset", "nope"], "unknown preset 'nope'"),
        (["--reps", "0"], "reps must be >= 1"),
        (["--rate", "700"], "unsupported loop rate"),
        (["--material", "granite"], "unknown material 'granite'"),
        (["--conditions", "C1,C9"], "unknown condition 'C9'"),
        (["--participants", "0"], "participants must be >= 1"),
        (["--labels", "missing-model.phm"], "missing-model.phm"),
    ],
)
def test_simulate_bad_input_is_one_line_and_writes_nothing(
    tmp_path: Path, args: list[str], message: str
) -> None:
    out = tmp_path / "out"
    proc = _cli("simulate", "--out", str(out), *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ('{"name": "x", "k_e_npm": 1000, "b_e_nspm": 1, "f_threshold_n": 1}', "kappa_mpns"),
        (
            '{"name": "x", "k_e_npm": -5, "b_e_nspm": 1, "f_threshold_n": 1, "kappa_mpns": 1e-5}',
            "k_e_npm must be >= 0",
        ),
        (
            '{"name": "x", "k_e_npm": "stiff", "b_e_nspm": 1, "f_threshold_n": 1,'
            ' "kappa_mpns": 1e-5}',
            "k_e_npm must be a number",
        ),
        (
            '{"name": "x", "k_e_npm": 1, "b_e_nspm": 1, "f_threshold_n": 1, "kappa_mpns": 1,'
            ' "hardness": 3}',
            "unknown field 'hardness'",
        ),
        ("not json", "not valid"),
    ],
)
def test_material_file_errors(tmp_path: Path, content: str, message: str) -> None:
    path = tmp_path / "m.json"
    path.write_text(content)
    with pytest.raises(InputError, match=message):
        load_material(str(path))


def test_material_file_json_and_toml(tmp_path: Path) -> None:
    j = tmp_path / "mdf.json"
    j.write_text(
        '{"name": "mdf", "k_e_npm": 15000, "b_e_nspm": 20, "f_threshold_n": 9,'
        ' "kappa_mpns": 9e-5, "push_factor": 1.1}'
    )
    t = tmp_path / "foam.toml"
    t.write_text(
        'name = "foam"\nk_e_npm = 3000\nb_e_nspm = 50\nf_threshold_n = 1\nkappa_mpns = 2e-4\n'
    )
    assert load_material(str(j)).k_e_npm == 15000
    assert load_material(str(t)).push_factor == 1.0
    assert PRESETS["plywood"].k_e_npm > PRESETS["cardboard"].k_e_npm  # plywood is stiffer


def test_participant_draws_are_seeded() -> None:
    a = draw_participant(np.random.default_rng(5), "P")
    b = draw_participant(np.random.default_rng(5), "P")
    c = draw_participant(np.random.default_rng(6), "P")
    assert a == b and a != c


def test_ground_truth_follows_the_physics() -> None:
    spec = preset("paper-testing", participants=1, reps=1, profile="fast")
    plan = plan_study(spec)
    run = simulate_planned(plan, plan.trials[:1])[0]
    rec = run.records
    truth, t = rec["truth"], rec["t_s"]
    # Idle, then Driving, then Contact, never back.
    assert truth[0] == 0 and truth[-1] == 2
    assert np.all(np.diff(truth) >= 0)
    t_drive = t[np.argmax(truth == 1)]
    t_contact = t[np.argmax(truth == 2)]
    assert abs(t_drive - run.onsets_s["driving"]) <= 1 / 500 + 1e-9
    assert abs(t_contact - run.onsets_s["contact"]) <= 1 / 500 + 1e-9
    # Before the hand reaches the handle (0.2 s reaction + 0.3 s reach) only the sensors'
    # noise, bias and the drill's vibration show; Idle ends below a few newtons.
    early = t < 0.4
    assert np.abs(rec["f_h_n"][early]).max() < 0.6
    assert np.abs(rec["f_h_n"][truth == 0]).max() < DRIVE_ONSET_N + 1.5
    # At contact the bit is at the surface.
    assert abs(rec["x_m"][np.argmax(truth == 2)] - spec.surface_m) < 0.002


def test_a_resting_hand_with_tremor_is_idle_and_driving_starts_with_intent() -> None:
    """Truth Driving is the paper's label (first intentional force above a threshold), not
    the touch: a hand resting on the handle, tremor and all, is Idle."""
    from controller.sim.participant import FAST, draw_trial
    from controller.sim.plant import REST, Plant, PlantConfig, Scene

    person = replace(FAST, rest_p=1.0, rest_n=0.8, tremor_n=0.6)
    intent = draw_trial(person, np.random.default_rng(2))
    assert intent.rest_s >= 0.3
    scene = Scene(person, intent, load_material("cardboard"), 4500.0, 0.2, seed=4)
    plant = Plant([scene], PlantConfig(rate_hz=500.0))
    resting, truth, f_vol = [], [], []
    for _ in range(2500):
        plant.measure()
        plant.advance(np.array([0.0]), np.array([PHASE.ARMED], dtype=np.int8))
        resting.append(plant.activity[0] == REST)
        truth.append(int(plant.truth[0]))
        f_vol.append(float(plant.f_vol[0]))
    resting_ = np.array(resting)
    truth_ = np.array(truth)
    f_h_rest = np.array(f_vol)[resting_]
    assert resting_.sum() >= 0.3 * 500 - 1
    assert np.all(truth_[resting_] == 0)  # resting: Idle
    assert 0.3 < np.median(f_h_rest) < DRIVE_ONSET_N  # a small resting force
    onset = int(np.argmax(truth_ == 1))
    assert abs(f_vol[onset]) > DRIVE_ONSET_N >= max(abs(f) for f in f_vol[:onset])


@pytest.mark.slow
def test_calibration_targets() -> None:
    """Trial 8-25 s, Driving peak speed 0.05-0.25 m/s, F_h in Contact 10-60 N, 5 mm drilled
    in 1-6 s: checked on most trials of both studies (docs/simulation.md quotes the values);
    the speed on every condition but T1, whose 2250 N s/m allows only about F_h / b."""
    rows = []
    for name, seed in (("paper-testing", 11), ("paper-training", 12)):
        result = simulate_study(preset(name, participants=4, reps=1, seed=seed), jobs=2)
        for trial, run in zip(result.plan.trials, result.runs, strict=True):
            rec = run.records
            truth, t, phase = rec["truth"], rec["t_s"], rec["phase"]
            target = np.flatnonzero(phase >= PHASE.TARGET)
            assert run.outcome == "done" and target.size
            contact = (truth == 2) & (phase < PHASE.TARGET)
            rows.append(
                (
                    t[-1],
                    rec["v_mps"][truth == 1].max(),
                    float(np.median(rec["f_h_n"][contact])),
                    t[target[0]] - run.onsets_s["contact"],
                    # T1's damping (2250 N s/m) limits its speed to F/b: not counted for speed.
                    trial.condition != "T1",
                )
            )
    arr = np.array(rows)

    def share(col: int, lo: float, hi: float) -> float:
        return float(np.mean((arr[:, col] >= lo) & (arr[:, col] <= hi)))

    assert share(0, 8.0, 25.0) >= 0.9
    speed = arr[arr[:, 4] > 0, 1]
    assert np.mean((speed >= 0.05) & (speed <= 0.25)) >= 0.9
    assert share(2, 10.0, 60.0) >= 0.9
    assert share(3, 1.0, 6.0) >= 0.85


@pytest.mark.parametrize("material", ["cardboard", "plywood"])
def test_plant_stability_threshold_by_analysis(material: str) -> None:
    """The paper's map (its testing system): the IOAC threshold at m = 50 lies in 250-300 on
    the testing workpiece, so b_low = 200 is unstable in Contact there; plywood is stiffer."""
    mat = PRESETS[material]
    ioac = critical_damping(plant_contact_loop(mat, alpha=1.0)).b_critical_nspm
    foac = critical_damping(plant_contact_loop(mat, alpha=0.85)).b_critical_nspm
    if material == "cardboard":
        assert 250.0 < ioac < 300.0
    else:
        ioac_card = critical_damping(plant_contact_loop(PRESETS["cardboard"])).b_critical_nspm
        assert ioac > ioac_card
    assert foac < 0.6 * ioac  # FOAC 0.85 lowers the threshold clearly


@pytest.mark.slow
def test_plant_stability_threshold_by_simulation() -> None:
    """An independent check of the analysis on the testing workpiece: the contact oscillation
    grows at b_low = 200 and decays above the threshold; FOAC 0.85 is stable far below it."""
    card = PRESETS["cardboard"]
    ioac = contact_growth(card, [200.0, 240.0, 300.0])
    assert not ioac[0].stable and not ioac[1].stable  # below the threshold it grows
    assert ioac[2].stable
    assert ioac[0].ratio > 1.5 and ioac[2].ratio < 0.7
    foac = contact_growth(card, [150.0], alpha=0.85)
    assert foac[0].stable  # far below the IOAC threshold, FOAC 0.85 is still stable


@pytest.mark.slow
def test_paper_effects_come_out_of_the_physics() -> None:
    """C2 and C3 lower the Driving effort against C1; C3 lowers the Contact oscillation."""
    result = simulate_study(preset("paper-testing", participants=6, reps=2, seed=21), jobs=2)
    summary = summarize(result)["conditions"]
    e = {c: summary[c]["effort_driving_j"] for c in ("C1", "C2", "C3")}
    a = {c: summary[c]["peak_osc_amplitude_contact_mps"] for c in ("C1", "C2", "C3")}
    assert e["C2"] < 0.9 * e["C1"] and e["C3"] < 0.9 * e["C1"]
    assert a["C3"] < 0.9 * a["C1"]


def test_simulate_cli_json_summary(tmp_path: Path) -> None:
    out = tmp_path / "s"
    proc = _cli(
        "simulate",
        "--preset",
        "paper-training",
        "--participants",
        "1",
        "--reps",
        "1",
        "--profile",
        "fast",
        "--conditions",
        "T1,T3",
        "--out",
        str(out),
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["trials"] == 2
    assert set(summary["conditions"]) == {"T1", "T3"}
    assert set(summary["conditions"]["T1"]) >= {
        "effort_driving_j",
        "mean_f_h_driving_n",
        "mean_v_driving_mps",
        "peak_osc_amplitude_contact_mps",
    }
    assert len(list((out / "trials").glob("*.phtrial"))) == 2


def test_user_material_drives_the_plant(tmp_path: Path) -> None:
    soft = replace(PRESETS["cardboard"], name="soft", k_e_npm=5000.0)
    path = tmp_path / "soft.json"
    path.write_text(json.dumps(soft.to_dict()))
    spec = preset(
        "paper-testing",
        participants=1,
        reps=1,
        profile="fast",
        conditions=("C1",),
        material=str(path),
    )
    run = simulate_study(spec, jobs=1).runs[0]
    assert run.outcome == "done"


def test_a_scene_placed_with_the_bit_in_the_material_stands_in_its_hole() -> None:
    """A robot stopped mid-drilling (a fault) and the next trial's scene placed where it
    stands: the bit sits in a hole of that depth, not 20 mm into a fresh surface (which would
    press it with k_e * 20 mm = 240 N and latch the force limit before homing could start)."""
    from controller.sim.participant import FAST, draw_trial
    from controller.sim.plant import Plant, PlantConfig, Scene

    scene = Scene(
        participant=FAST,
        intent=draw_trial(FAST, np.random.default_rng(1)),
        material=load_material("plywood"),
        rpm=2000.0,
        surface_m=0.2,
        seed=3,
    )
    plant = Plant([scene], PlantConfig(rate_hz=500.0))
    plant.place(np.array([0.22]))
    assert plant.hole_m[0] == pytest.approx(0.02)
    for _ in range(50):
        plant.advance(np.array([-0.01]), np.array([PHASE.HOMING], dtype=np.int8))
        assert plant.f_env[0] == 0.0  # backing out of its own hole: nothing pushes
    assert plant.x[0] < 0.22


@pytest.mark.parametrize(
    ("text", "field", "value"),
    [
        ("sensor_noise_scale=3", "sensor_noise_scale", 3.0),
        ("bias_drift_scale=3,robot_bandwidth_scale=0.5", "robot_bandwidth_scale", 0.5),
        ("motor_whole_trial=false", "motor_whole_trial", False),
        ("register_stiffness=0", "register_stiffness", False),
        (" ff_learning_rate = 0 ", "ff_learning_rate", 0.0),
    ],
)
def test_world_options_parse(text: str, field: str, value: object) -> None:
    from analysis.study import parse_world

    assert getattr(parse_world(text), field) == value


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("noise=3", "KEY one of"),
        ("sensor_noise_scale", "KEY=VALUE"),
        ("sensor_noise_scale=loud", "sensor_noise_scale must be a number"),
        ("sensor_noise_scale=0", "sensor_noise_scale must be > 0"),
        ("motor_whole_trial=maybe", "motor_whole_trial must be true or false"),
        ("ff_learning_rate=2", "ff_learning_rate must be 0-1"),
    ],
)
def test_world_options_bad_input(text: str, message: str) -> None:
    from analysis.study import parse_world

    with pytest.raises(InputError, match=message):
        parse_world(text)


def test_world_options_reach_the_plant() -> None:
    from analysis.study import WorldSpec

    base = WorldSpec().plant_config(500.0)
    shifted = WorldSpec(
        sensor_noise_scale=3, bias_drift_scale=3, robot_bandwidth_scale=0.5, motor_whole_trial=False
    ).plant_config(500.0)
    assert shifted.sensors.noise_n == 3 * base.sensors.noise_n
    assert shifted.sensors.drift_sd_nps == 3 * base.sensors.drift_sd_nps
    assert shifted.robot.bandwidth_rad_s == 0.5 * base.robot.bandwidth_rad_s
    assert base.drill.motor_whole_trial and not shifted.drill.motor_whole_trial


def test_expected_damping_adapts_to_what_was_felt_in_order() -> None:
    """An exponential average over the person's earlier trials, in their order, from the
    conditions alone (so a study stays batch-parallel)."""
    from controller.sim.participant import expected_damping

    assert expected_damping(200.0, [400.0, 400.0, 200.0], 0.5) == [200.0, 300.0, 350.0]
    plan = plan_study(preset("paper-testing", participants=2, seed=3))
    felt = {"C1": 400.0, "C2": 200.0, "C3": 200.0}
    for person in plan.participants:
        mine = [t for t in plan.trials if t.participant == person.code]
        want = expected_damping(person.ff_nspm, [felt[t.condition] for t in mine])
        assert [t.expected_damping_nspm for t in mine] == want
    k_reg = [t.registered_stiffness_npm for t in plan.trials]
    k_e = plan.material.k_e_npm
    assert len(set(k_reg)) == len(k_reg) and all(0.6 * k_e < k < 1.6 * k_e for k in k_reg)


def test_the_motor_runs_in_idle_unless_switched_off() -> None:
    """Spindle vibration at the interaction sensor before anyone touches the handle."""
    from controller.sim.participant import FAST, draw_trial
    from controller.sim.plant import DrillModel, Plant, PlantConfig, Scene, SensorModel

    quiet = SensorModel(noise_n=0.0, tare_residue_sd_n=0.0, drift_sd_nps=0.0, quantum_n=1e-6)
    spread = {}
    for on in (True, False):
        scene = Scene(
            FAST,
            draw_trial(FAST, np.random.default_rng(1)),
            PRESETS["cardboard"],
            4500.0,
            0.2,
            seed=2,
        )
        cfg = PlantConfig(rate_hz=500.0, sensors=quiet, drill=DrillModel(motor_whole_trial=on))
        plant = Plant([scene], cfg)
        f = []
        for _ in range(50):  # 0.1 s: still waiting for START
            f.append(float(plant.measure()["f_int_n"][0]))
            plant.advance(np.array([0.0]), np.array([PHASE.NONE], dtype=np.int8))
        spread[on] = float(np.std(f))
    assert spread[True] > 0.1 and spread[False] < 1e-6


def test_bias_drifts_during_a_trial() -> None:
    from controller.sim.participant import FAST, draw_trial
    from controller.sim.plant import Plant, PlantConfig, Scene, SensorModel

    drift = SensorModel(noise_n=0.0, drift_sd_nps=0.05, tare_residue_sd_n=0.1)
    scene = Scene(
        FAST, draw_trial(FAST, np.random.default_rng(1)), PRESETS["cardboard"], 4500.0, 0.2, seed=7
    )
    plant = Plant([scene], PlantConfig(rate_hz=500.0, sensors=drift))
    start = plant.bias_h[0]
    for _ in range(1000):
        plant.advance(np.array([0.0]), np.array([PHASE.NONE], dtype=np.int8))
    assert plant.bias_h[0] != start  # 2 s later the bias has moved, linearly
    assert (plant.bias_h[0] - start) == pytest.approx(2.0 * plant._drift_h[0] * 500.0, rel=1e-6)


def test_hesitant_population_is_drawn_from_its_own_distributions() -> None:
    a = plan_study(preset("paper-testing", participants=6, population="hesitant"))
    assert all(p.react_start_s >= 1.0 and p.rest_p >= 0.7 for p in a.participants)
    with pytest.raises(InputError, match="unknown population 'calm'"):
        preset("paper-testing", population="calm")


@pytest.mark.parametrize(
    ("f_h", "f_int", "label"),
    [
        (0.0, 0.0, 0),  # nothing: Idle
        (1.0, 1.0, 1),  # a steady grip: Driving by |F_h|
        (20.0, 5.0, 2),  # the forces part ways: Contact
    ],
)
def test_the_audits_three_threshold_rule(f_h: float, f_int: float, label: int) -> None:
    from benchmarks.cues import rule_labels

    n = 200
    out = rule_labels(np.full(n, f_h), np.full(n, f_int))
    assert out[-1] == label
    wobble = 0.3 * np.sin(np.arange(n) * 2 * np.pi * 10 / 500)  # 10 Hz tremor, 0.21 N std
    assert rule_labels(wobble, wobble)[-1] == 1  # the spread term alone says Driving
