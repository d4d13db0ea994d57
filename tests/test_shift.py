"""The domain-shift suite (analysis/shift.py, `phrilab evaluate --suite shift`): its rows'
worlds, the JSON contract, the cache, and an unseen material given by file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from analysis.datasets import load_folder
from analysis.evaluation import source_labeller
from analysis.shift import ShiftConfig, default_material, run_suite, shift_rows
from controller.errors import InputError
from controller.sim.material import load_material
from controller.sources import RulesSource

TINY = ShiftConfig(participants=1, reps=1, conditions=("C1",))
ROWS = [
    "testing (no shift)",
    "material foam",
    "rpm 1000",
    "rpm 6000",
    "sensor noise x3",
    "bias drift x3",
    "hesitant population",
    "robot bandwidth x0.5",
]


def test_rows_change_one_thing_each() -> None:
    rows = shift_rows(ShiftConfig())
    assert [r.name for r in rows] == ROWS
    base = rows[0].spec
    assert (base.material, base.rpm, base.population, base.seed) == (
        "cardboard",
        4500.0,
        "testing",
        101,
    )
    assert base.conditions == ("C1", "C2", "C3") and base.participants == 8 and base.reps == 2
    by = {r.name: r.spec for r in rows}
    assert by["rpm 6000"].rpm == 6000.0 and by["rpm 1000"].rpm == 1000.0
    assert by["sensor noise x3"].world.sensor_noise_scale == 3.0
    assert by["bias drift x3"].world.bias_drift_scale == 3.0
    assert by["robot bandwidth x0.5"].world.robot_bandwidth_scale == 0.5
    assert by["hesitant population"].population == "hesitant"
    foam = load_material(default_material())
    assert by["material foam"].material == default_material()
    for preset in ("plywood", "cardboard"):  # outside both studies' materials
        other = load_material(preset)
        assert foam.k_e_npm < min(other.k_e_npm, 12500.0)
        assert foam.f_threshold_n < other.f_threshold_n
    for r in rows[1:]:  # everything else as in the testing world
        assert r.spec.seed == base.seed and r.spec.conditions == base.conditions


def test_a_bad_material_file_fails_before_any_simulation(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x", "k_e_npm": -1}')
    with pytest.raises(InputError, match="bad.json"):
        shift_rows(ShiftConfig(materials=(str(bad),)))


@pytest.mark.slow
@pytest.mark.timeout(900)  # eight one-trial studies simulated, twice as slow on a loaded host
def test_a_tiny_suite_runs_caches_and_takes_a_material_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from phrilab.cli import main

    board = tmp_path / "board.json"
    board.write_text(
        json.dumps(
            {
                "name": "hardboard",
                "k_e_npm": 60000.0,
                "b_e_nspm": 15.0,
                "f_threshold_n": 14.0,
                "kappa_mpns": 6e-5,
                "push_factor": 1.3,
            }
        )
    )
    cache = tmp_path / "cache"
    args = ["evaluate", "--source", "rules", "--suite", "shift", "--participants", "1"]
    args += ["--reps", "1", "--conditions", "C1", "--cache", str(cache), "--json"]
    args += ["--material", str(board)]
    assert main(args) == 0
    first = json.loads(capsys.readouterr().out)
    names = [r["name"] for r in first["rows"]]
    assert names == [n if n != "material foam" else "material hardboard" for n in ROWS]
    for row in first["rows"]:
        assert {
            "name",
            "raw_accuracy",
            "processed_accuracy",
            "delay_ms_median",
            "false_transitions_per_trial",
        } <= row.keys()
        assert 0.0 <= row["processed_accuracy"] <= 1.0 and row["trials"] == 1
    folders = sorted(p.name for p in cache.iterdir())
    assert len(folders) == len(ROWS)
    # each row's study is the world it names (read back from the cached trial files)
    for folder in folders:
        (trial,) = load_folder(cache / folder)
        assert trial.condition == "C1"
    meta = json.loads((cache / next(f for f in folders if "noise" in f) / "study.json").read_text())
    assert meta["spec"]["world"]["sensor_noise_scale"] == 3.0
    meta = json.loads(
        (cache / next(f for f in folders if "material" in f) / "study.json").read_text()
    )
    assert meta["material"]["name"] == "hardboard"
    # a second run reads the cache: nothing new, the same figures
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out) == first
    assert sorted(p.name for p in cache.iterdir()) == folders
    # the library call gives the same rows as the verb
    direct = run_suite(
        ShiftConfig(participants=1, reps=1, conditions=("C1",), materials=(str(board),)),
        source_labeller(lambda b, r: RulesSource(b, r)),
        source="rules",
        cache=cache,
    )
    assert direct == first


def test_suite_options_are_checked(capsys: pytest.CaptureFixture[str]) -> None:
    from phrilab.cli import main

    assert main(["evaluate", "--source", "rules", "--suite", "shift", "--data", "x"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["evaluate", "--source", "recorded", "--suite", "shift"]) == 2
    assert "--source recorded needs --data" in capsys.readouterr().err
    assert main(["evaluate", "--source", "rules"]) == 2
    assert "--data" in capsys.readouterr().err
