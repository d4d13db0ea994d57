"""`phrilab sweep`: the spec's checks, the same numbers on the local pool and on a real local
Ray instance, and resuming (in process, and after killing a real sweep process).

Tiny studies only: 1 participant of the fast profile, C1 and C3 once each, a 5 cm approach.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from analysis.study import (
    WorldSpec,
    draw_specs,
    preset,
    simulate_studies,
    summarize,
)
from analysis.sweep import load_sweep, parse_sweep, run_sweep
from controller.errors import InputError

BASE: dict[str, Any] = {
    "participants": 1,
    "reps": 1,
    "conditions": ["C1", "C3"],
    "profile": "fast",
    "surface": 0.05,
}


def _spec(vary: dict[str, Any], draws: int = 2, **base: Any) -> dict[str, Any]:
    return {"draws": draws, "base": {**BASE, **base}, "vary": vary}


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"base": BASE}, r"\[vary\]: the grid is empty"),
        (_spec({}), r"\[vary\]: the grid is empty"),
        (_spec({"rpm": []}), r"vary\.rpm: give a non-empty list"),
        (_spec({"rpm": 3000}), r"vary\.rpm: give a non-empty list"),
        (_spec({"speed": [1, 2]}), r"vary\.speed\[0\]: unknown parameter 'speed'"),
        (_spec({"rpm": [3000, "fast"]}), r"vary\.rpm\[1\] must be a number"),
        (_spec({"rpm": [3000, 50]}), r"vary\.rpm\[1\] = 50\.0: rpm must be between"),
        (_spec({"participants": [1, 1.5]}), r"vary\.participants\[1\] must be an integer"),
        (_spec({"material": ["oak"]}), r"vary\.material\[0\] = 'oak': unknown material"),
        (_spec({"labels": ["guess"]}), r"vary\.labels\[0\] = 'guess': unknown labels"),
        (_spec({"sensor_noise_scale": [1, -2]}), r"vary\.sensor_noise_scale\[1\] = -2\.0"),
        (
            _spec({"register_surface": [True, 2]}),
            r"register_surface\[1\] must be true or false",
        ),
        (_spec({"rpm": [3000, 3000]}), r"vary\.rpm: a value is given twice"),
        (_spec({"rpm": [3000]}, draws=0), r"draws must be >= 1"),
        (_spec({"rpm": [3000]}, reps=0), r"\[base\]: reps must be >= 1"),
        (_spec({"rpm": [3000]}, color="red"), r"base\.color: unknown parameter 'color'"),
        ({**_spec({"rpm": [3000]}), "grid": {}}, r"unknown key 'grid'"),
    ],
)
def test_spec_errors_name_the_key(raw: dict[str, Any], message: str) -> None:
    with pytest.raises(InputError, match=message):
        parse_sweep(raw)


def test_the_grid_is_every_combination_over_the_base(tmp_path: Path) -> None:
    (tmp_path / "thin.toml").write_text(
        'name = "thin"\nk_e_npm = 9000.0\nb_e_nspm = 20.0\nf_threshold_n = 3.0\nkappa_mpns = 4e-5\n'
    )
    spec_file = tmp_path / "sweep.toml"
    spec_file.write_text(
        "draws = 3\n[base]\nseed = 7\nparticipants = 2\nworld = {sensor_noise_scale = 2}\n"
        '[vary]\nmaterial = ["cardboard", "thin.toml"]\nrobot_bandwidth_scale = [0.5, 1]\n'
        "labels = ['oracle', 'rules']\n"
    )
    sweep = load_sweep(spec_file)
    assert len(sweep.cells) == 8
    last = sweep.cells[-1]
    assert last.params == {
        "material": str(tmp_path / "thin.toml"),  # relative to the spec's folder
        "robot_bandwidth_scale": 1.0,
        "labels": "rules",
    }
    assert last.spec == replace(
        preset("paper-testing", seed=7, participants=2, labels="rules"),
        material=str(tmp_path / "thin.toml"),
        world=WorldSpec(sensor_noise_scale=2.0, robot_bandwidth_scale=1.0),
    )
    assert sweep.cells[0].spec.world.robot_bandwidth_scale == 0.5
    assert len({c.key for c in sweep.cells}) == 8


@pytest.fixture(scope="module")
def ray_instance() -> Iterator[Any]:
    """One real local Ray instance for the module (2 CPUs, no dashboard)."""
    import ray  # in requirements.lock: make test installs it

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
@pytest.mark.timeout(900)  # a loaded host: Ray's start-up alone took 27 s at load 18
def test_local_and_ray_give_the_same_numbers_and_a_rerun_computes_nothing(
    tmp_path: Path, ray_instance: Any
) -> None:
    sweep = parse_sweep(_spec({"rpm": [3000, 4500]}, seed=3))
    local = run_sweep(sweep, tmp_path / "local", "local", jobs=2)
    on_ray = run_sweep(sweep, tmp_path / "ray", "ray")
    assert local["engine"] == "local" and on_ray["engine"] == "ray"
    assert local["resumed"] == on_ray["resumed"] == 0
    assert local["cells"] == on_ray["cells"]
    # An independent path: cell 1's second draw simulated here, alone, and summarised.
    cell = sweep.cells[1]
    (alone,) = simulate_studies(draw_specs(cell.spec, 2)[1:], jobs=1)
    summary = summarize(alone)
    assert alone.plan.spec.seed == 4
    assert local["cells"][1]["params"] == {"rpm": 4500.0}
    assert local["cells"][1]["draws"][1] == {"draw": 2, "seed": 4, "effects": summary["effects"]}
    conditions = local["cells"][1]["conditions"]
    assert conditions["C1"]["n"] == conditions["C3"]["n"] == 2
    effect = local["cells"][1]["effects"]["effort_driving_j"]["C3"]
    assert effect["n"] == 2 and effect["median"] is not None

    import pyarrow.parquet as pq

    rows = pq.read_table(tmp_path / "ray" / "cells.parquet").to_pylist()
    assert [(r["cell_index"], r["draw"], r["draw_seed"], r["rpm"]) for r in rows] == [
        (0, 1, 3, 3000.0),
        (0, 2, 4, 3000.0),
        (1, 1, 3, 4500.0),
        (1, 2, 4, 4500.0),
    ]
    assert rows == pq.read_table(tmp_path / "local" / "cells.parquet").to_pylist()
    row = rows[3]
    assert row["C3.effort_driving_j"] == summary["conditions"]["C3"]["effort_driving_j"]
    assert row["effect.effort_driving_j.C3"] == summary["effects"]["effort_driving_j"]["C3"]
    assert row["C1.n"] == 1 and row["C1.n_excluded"] == 0
    report = (tmp_path / "ray" / "report.html").read_text()
    assert "Effects against rpm" in report and "data:image/png;base64," in report
    assert (tmp_path / "ray" / "figures" / "effect-vs-rpm.svg").stat().st_size > 0

    stamp = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "local" / "cells").iterdir()}
    again = run_sweep(sweep, tmp_path / "local", "local", jobs=2)
    assert again["resumed"] == 2 and again["cells"] == local["cells"]
    assert stamp == {p.name: p.stat().st_mtime_ns for p in (tmp_path / "local" / "cells").iterdir()}


def _phrilab(*args: str) -> list[str]:
    return [sys.executable, "-m", "phrilab", *args]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_killed_sweep_continues_where_it_stopped(tmp_path: Path) -> None:
    spec_file = tmp_path / "sweep.toml"
    spec_file.write_text(
        "draws = 1\n[base]\nparticipants = 1\nreps = 1\n"
        "profile = 'fast'\nsurface = 0.05\n[vary]\nconditions = ['C1,C3', 'C1', 'C3']\n"
    )
    out = tmp_path / "out"
    cells = out / "cells"
    args = _phrilab("sweep", str(spec_file), "--engine", "local", "--jobs", "1", "--out", str(out))
    proc = subprocess.Popen(args, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 600
        while not (cells.is_dir() and any(p.suffix == ".json" for p in cells.iterdir())):
            assert proc.poll() is None, "the sweep ended before it could be killed"
            assert time.monotonic() < deadline, "no cell was written"
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    first = {p.name: p.stat().st_mtime_ns for p in cells.glob("*.json")}
    assert 1 <= len(first) < 3 and not (out / "cells.parquet").exists()
    done = subprocess.run(
        [*args, "--json"], capture_output=True, text=True, check=True, timeout=300
    )
    document = json.loads(done.stdout)  # nothing but the document on stdout
    assert document["resumed"] == len(first)
    assert [c["params"]["conditions"] for c in document["cells"]] == ["C1,C3", "C1", "C3"]
    assert [c["reference"] for c in document["cells"]] == ["C1", "C1", "C3"]
    for name, stamp in first.items():
        assert (cells / name).stat().st_mtime_ns == stamp  # not recomputed
    assert len(list(cells.glob("*.json"))) == 3

    import pyarrow.parquet as pq

    rows = pq.read_table(out / "cells.parquet").to_pylist()  # cells with other conditions
    assert [(r["C1.n"], r["C3.n"]) for r in rows] == [(1, 1), (1, None), (None, 1)]


def test_a_folder_that_is_not_a_sweep_is_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    sweep = parse_sweep(_spec({"rpm": [3000]}))
    with pytest.raises(InputError, match="holds no sweep"):
        run_sweep(sweep, tmp_path)
    with pytest.raises(InputError, match="--address is for the ray engine"):
        run_sweep(sweep, tmp_path / "new", "local", address="127.0.0.1:6379")
    bad = subprocess.run(
        _phrilab("sweep", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")),
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "cannot read sweep spec" in bad.stderr
