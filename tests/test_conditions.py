"""Condition library and condition files (controller/conditions.py), and `phrilab conditions`.

The expected numbers are the paper's (Table 2 and Sec. 3.1), written out here by hand.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from controller.conditions import (
    Condition,
    library,
    load_conditions,
    parse_condition,
    parse_conditions,
    resolve,
)
from controller.errors import InputError
from phrilab.cli import main

# name: (controller, schedule, m, b, alpha); tables are (idle, driving, contact) for fixed and
# subtask schedules, (start, contact) for distance schedules.
PAPER = {
    "C1": ("ioac", "fixed", (50, 50, 50), (400, 400, 400), (1, 1, 1)),
    "C2": ("ioac", "subtask", (50, 50, 50), (300, 200, 400), (1, 1, 1)),
    "C3": ("foac", "subtask", (50, 50, 50), (300, 200, 400), (1.0, 1.0, 0.85)),
    "F200": ("ioac", "fixed", (50, 50, 50), (200, 200, 200), (1, 1, 1)),  # control
    "FO200": ("foac", "fixed", (50, 50, 50), (200, 200, 200), (0.85, 0.85, 0.85)),  # control
    "T1": ("ioac", "fixed", (30, 30, 30), (2250, 2250, 2250), (1, 1, 1)),
    "T2": ("foac", "distance", (69, 69), (711, 711), (1.0, 0.85)),
    "T3": ("ioac", "distance", (69, 30), (711, 2250), (1, 1)),
}


def test_library_holds_the_papers_conditions() -> None:
    lib = library()
    assert sorted(lib) == sorted(PAPER)
    for name, (controller, schedule, m, b, alpha) in PAPER.items():
        c = lib[name]
        assert (c.controller, c.schedule) == (controller, schedule), name
        assert (c.m, c.b, c.alpha) == (m, b, alpha), name
        assert c.description
    assert lib["C2"].t_w_s == lib["C3"].t_w_s == 0.2  # t_w = 200 ms
    assert lib["C2"].ramp == lib["C3"].ramp == "linear"  # the paper's linear change


def test_initial_settings() -> None:
    lib = library()
    assert lib["C3"].initial == (50, 300, 1.0)
    assert lib["T3"].initial == (69, 711, 1.0)
    assert lib["C1"].initial == (50, 400, 1.0)


@pytest.mark.parametrize("name", sorted(PAPER))
def test_round_trip_through_to_dict(name: str) -> None:
    c = library()[name]
    snapshot = c.to_dict()
    assert parse_condition(json.loads(json.dumps(snapshot))) == c


def test_snapshot_spells_out_tables() -> None:
    lib = library()
    assert lib["C1"].to_dict()["b"] == 400
    assert lib["C3"].to_dict()["alpha"] == {"idle": 1.0, "driving": 1.0, "contact": 0.85}
    assert lib["C2"].to_dict()["m"] == {"idle": 50, "driving": 50, "contact": 50}
    assert lib["T3"].to_dict()["b"] == [711, 2250]
    assert lib["C2"].to_dict()["t_w_s"] == 0.2


def test_defaults() -> None:
    c = parse_condition({"name": "X", "controller": "ioac", "m": 10, "b": 100})
    assert c.schedule == "fixed" and c.alpha == (1.0, 1.0, 1.0)
    assert c.t_w_s == 0.2 and c.ramp == "linear"


JSON_FILE = {
    "conditions": [
        {"name": "soft", "controller": "ioac", "m": 20, "b": 150},
        {
            "name": "smooth",
            "controller": "foac",
            "schedule": "subtask",
            "m": 50,
            "b": {"idle": 300, "driving": 200, "contact": 400},
            "alpha": {"idle": 1, "driving": 1, "contact": 0.9},
            "t_w_s": 0.3,
            "ramp": "minimum-jerk",
        },
    ]
}

TOML_FILE = """
[[conditions]]
name = "soft"
controller = "ioac"
m = 20
b = 150

[[conditions]]
name = "smooth"
controller = "foac"
schedule = "subtask"
m = 50
b = { idle = 300, driving = 200, contact = 400 }
alpha = { idle = 1, driving = 1, contact = 0.9 }
t_w_s = 0.3
ramp = "minimum-jerk"
"""


def test_json_and_toml_files_give_the_same_conditions(tmp_path: Path) -> None:
    pj, pt = tmp_path / "c.json", tmp_path / "c.toml"
    pj.write_text(json.dumps(JSON_FILE))
    pt.write_text(TOML_FILE)
    a, b = load_conditions(pj), load_conditions(pt)
    assert a == b
    assert list(a) == ["soft", "smooth"]
    s = a["smooth"]
    assert s.alpha == (1.0, 1.0, 0.9) and s.t_w_s == 0.3 and s.ramp == "minimum-jerk"
    assert a["soft"].b == (150.0, 150.0, 150.0)
    # a bare list works too
    pj.write_text(json.dumps(JSON_FILE["conditions"]))
    assert load_conditions(pj) == a


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read"):
        load_conditions(tmp_path / "missing.json")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[conditions]\nname = ")
    with pytest.raises(InputError, match="not valid toml"):
        load_conditions(bad)
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(InputError, match="not valid json"):
        load_conditions(bad)
    bad.write_bytes(b"\xff\xfe{")
    with pytest.raises(InputError, match="UTF-8"):
        load_conditions(bad)


def _c(**over: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "name": "X",
        "controller": "foac",
        "schedule": "subtask",
        "m": 50,
        "b": {"idle": 300, "driving": 200, "contact": 400},
        "alpha": {"idle": 1, "driving": 1, "contact": 0.85},
    }
    base.update(over)
    return {k: v for k, v in base.items() if v is not None}


@pytest.mark.parametrize(
    "raw, match",
    [
        (_c(m=0), r"\.m: m must be > 0"),
        (_c(m=-3), r"\.m: m must be > 0"),
        (_c(b={"idle": 300, "driving": 0, "contact": 400}), r"\.b\.driving: b must be > 0"),
        (_c(schedule="fixed", b=-1), r"\.b: b must be > 0"),
        (_c(alpha={"idle": 1, "driving": 1, "contact": 0}), r"\.alpha\.contact: alpha"),
        (_c(alpha={"idle": 1.1, "driving": 1, "contact": 0.8}), r"\.alpha\.idle: alpha"),
        (_c(schedule="distance", b=300, alpha=[1.0, 1.5]), r"\.alpha\[1\]: alpha"),
        (_c(controller="ioac"), r"\.alpha\.contact: an ioac condition needs alpha = 1"),
        (_c(t_w_s=-0.1), r"\.t_w_s: must be >= 0"),
        (_c(t_w_s="0.2"), r"\.t_w_s: expected a number"),
        (_c(colour="red"), r"unknown field 'colour'"),
        (
            _c(b={"idle": 300, "driving": 200, "contact": 400, "drilling": 1}),
            r"\.b: unknown subtask 'drilling'",
        ),
        (_c(b={"idle": 300, "driving": 200}), r"\.b: missing subtask 'contact'"),
        (_c(name=None), r"\.name: required"),
        (_c(name="  "), r"\.name: required"),
        (_c(controller=None), r"\.controller: must be one of"),
        (_c(controller="pid"), r"\.controller: must be one of"),
        (_c(m=None), r"\.m: required"),
        (_c(b=None), r"\.b: required"),
        (_c(schedule="weekly"), r"\.schedule: must be one of"),
        (_c(ramp="cubic"), r"\.ramp: must be one of"),
        (_c(m=float("nan")), r"\.m: must be finite"),
        (_c(m=True), r"\.m: expected a number"),
        (_c(schedule="distance", m=[1, 2, 3]), r"\.m: expected a number or a \[start, contact\]"),
        (_c(b=[300, 200, 400]), r"\.b: expected a number or an \{idle, driving, contact\}"),
        (_c(description=3), r"\.description: must be a string"),
    ],
)
def test_rejects_bad_conditions_naming_the_field(raw: dict[str, Any], match: str) -> None:
    with pytest.raises(InputError, match=match):
        parse_condition(raw)


def test_rejects_bad_lists() -> None:
    with pytest.raises(InputError, match="duplicate condition name 'X'"):
        parse_conditions([_c(), _c(b=300, schedule="fixed", alpha=1.0)])
    with pytest.raises(InputError, match="non-empty list"):
        parse_conditions([])
    with pytest.raises(InputError, match="non-empty list"):
        parse_conditions({"conditions": {"name": "X"}})
    with pytest.raises(InputError, match=r"conditions\[1\]: expected a table"):
        parse_conditions([_c(), 3])


def test_resolve() -> None:
    extra = {"X": parse_condition(_c())}
    got = resolve(["C1", "X"], extra)
    assert [c.name for c in got] == ["C1", "X"]
    assert isinstance(got[1], Condition)
    with pytest.raises(InputError, match="unknown condition 'C9'"):
        resolve(["C9"])


# --- phrilab conditions -------------------------------------------------------------------


def test_cli_lists_the_library(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["conditions"]) == 0
    out = capsys.readouterr().out
    for name in PAPER:
        assert name in out
    assert "2250" in out and "0.85" in out and "distance" in out


def test_cli_json_prints_canonical_snapshots(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["conditions", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [d["name"] for d in data["conditions"]] == list(library())
    assert {d["name"]: parse_condition(d) for d in data["conditions"]} == library()


def test_cli_check(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.toml"
    good.write_text(TOML_FILE)
    assert main(["conditions", "--check", str(good)]) == 0
    out = capsys.readouterr().out
    assert "smooth" in out and "soft" in out and "minimum-jerk" in out
    assert main(["conditions", "--check", str(good), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [d["name"] for d in data["conditions"]] == ["soft", "smooth"]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([_c(m=0)]))
    assert main(["conditions", "--check", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("phrilab conditions: error:") and ".m: m must be > 0" in err[0]


def test_in_contact_is_the_drilling_setting_of_every_schedule() -> None:
    lib = library()
    assert lib["C1"].in_contact == (50.0, 400.0, 1.0)  # fixed
    assert lib["C3"].in_contact == (50.0, 400.0, 0.85)  # subtask: the Contact column
    assert lib["T2"].in_contact == (69.0, 711.0, 0.85)  # distance: at the surface
