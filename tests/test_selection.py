"""Model selection on held-out training participants (analysis/selection.py) and the rules
file option of `phrilab evaluate`."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from test_training import trials

from analysis.datasets import DatasetConfig
from analysis.selection import CANDIDATES, choose, fit_model, select_model, split_participants
from analysis.training import TrainConfig
from controller.errors import InputError
from controller.sources import RuleParams, load_rule_params

pytest.importorskip("torch")


def test_the_split_holds_whole_participants_out() -> None:
    data = trials(8)  # participants P0-P3, two trials each
    fit, select = split_participants(data, n_fit=2)
    assert {t.participant for t in fit} == {"P0", "P1"}
    assert {t.participant for t in select} == {"P2", "P3"}
    assert len(fit) + len(select) == len(data)
    with pytest.raises(InputError, match="need more than 4"):
        split_participants(data, n_fit=4)


def test_candidates_are_scored_on_the_held_out_participants(tmp_path: Path) -> None:
    data = trials(8)
    fit, select = split_participants(data, n_fit=2)
    quick = {name: replace(CANDIDATES[name], epochs=1) for name in ("standard", "asinh+flip")}
    scored = select_model(fit, select, quick, models_dir=tmp_path)
    assert [s.name for s in scored] == ["standard", "asinh+flip"]
    for s in scored:  # every selection trial, and only those, was scored
        assert {t.key for t in s.select.trials} == {t.key for t in select}
        assert s.path is not None and s.path.exists()
    best = choose(scored)
    assert best.select.processed["overall"].accuracy == max(
        s.select.processed["overall"].accuracy for s in scored
    )
    # a stored model is reused for its own configuration, refused for another
    again, _ = fit_model("asinh+flip", scored[1].config, fit, tmp_path)
    assert again.sha256 == scored[1].model.sha256
    other = TrainConfig(epochs=1, dataset=DatasetConfig(stride=7))
    with pytest.raises(InputError, match="another configuration"):
        fit_model("asinh+flip", other, fit, tmp_path)


def test_a_rules_file_is_read_and_checked(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = RuleParams(contact_on_n=3.0, contact_off_n=1.0, spread_n=None)
    good = tmp_path / "rules.json"
    good.write_text(json.dumps({"format": "phrilab-rules", "params": p.to_dict()}))
    assert load_rule_params(good) == p
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "phrilab-rules", "params": {"grip_on_n": -1}}))
    with pytest.raises(InputError, match="grip_on_n"):
        load_rule_params(bad)
    with pytest.raises(InputError, match="phrilab-rules"):
        bad.write_text("{}")
        load_rule_params(bad)
    from phrilab.cli import main

    assert main(["evaluate", "--model", "m.phm", "--rules", str(good), "--data", "x"]) == 2
    assert "--rules is only used with --source rules" in capsys.readouterr().err
