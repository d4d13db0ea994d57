"""The feature ablation (paper Sec. 5: 65 % without F_h): a model on a subset of (v, F_int,
F_h) trains, records its features in the model file, and runs the same in the controller's
numpy path, in torch and offline."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_training import RATE, records, trials

from analysis.datasets import DatasetConfig
from analysis.evaluation import evaluate, mlp_labeller, mlp_raw_labels
from analysis.training import TrainConfig, save_model, torch_reference, train
from controller.errors import InputError
from controller.mlp import MlpSource, load_model
from controller.sources import FEATURES, Observation, parse_features

torch = pytest.importorskip("torch")


def test_feature_names_parse_to_the_features_in_order() -> None:
    assert parse_features("v,f_int") == ("v_mps", "f_int_n")
    assert parse_features("f_h, v") == ("v_mps", "f_h_n")  # FEATURES order, whatever given
    assert parse_features("f_h_n") == ("f_h_n",)
    assert parse_features("v,f_int,f_h") == FEATURES
    with pytest.raises(InputError, match="unknown feature 'force'"):
        parse_features("v,force")
    with pytest.raises(InputError, match="at least one"):
        parse_features(" , ")
    with pytest.raises(InputError, match="FEATURES order"):
        DatasetConfig(features=("f_h_n", "v_mps"))


@pytest.mark.parametrize("features", [("v_mps", "f_int_n"), ("f_h_n",), ("v_mps", "f_h_n")])
def test_a_feature_subset_round_trips(features: tuple[str, ...], tmp_path: Path) -> None:
    cfg = TrainConfig(
        epochs=1,
        seed=2,
        dataset=DatasetConfig(stride=10, transform="asinh", features=features),
    )
    trained = train(trials(), cfg)
    path = save_model(trained, tmp_path / "m.phm")
    model = load_model(path)
    assert model.features == features
    assert model.header["features"] == list(features)
    assert model.n_inputs == 60 * len(features)
    assert model.scale is not None and len(model.scale) == len(model.mean) == len(features)
    # numpy (the controller's path) against the torch twin on raw windows of these features
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1, (500, model.n_inputs)) * np.tile([0.02, 5.0, 5.0][: len(features)], 60)
    with torch.no_grad():
        ref = torch_reference(model)(torch.from_numpy(x).float()).numpy()
    assert np.abs(model.forward(x) - ref).max() < 1e-5
    # the online source picks the model's features out of the full observation
    rec = records(42)
    src = MlpSource(model, 1)
    src.reset()
    online = np.empty(len(rec), dtype=np.int8)
    for k in range(len(rec)):
        src.update(
            Observation(
                t_s=float(rec["t_s"][k]),
                x_m=0.0,
                v_mps=float(rec["v_mps"][k]),
                f_int_n=float(rec["f_int_n"][k]),
                f_h_n=float(rec["f_h_n"][k]),
                truth=-1,
            )
        )
        online[k] = src.raw[0]
    t = trials(1)[0]
    t = type(t)(**{**t.__dict__, "records": rec})
    offline = mlp_raw_labels(model, t)
    assert np.mean(online == offline) > 0.999  # B = 1 float32 path against float64: ties only
    ev = evaluate([t], mlp_labeller(model))
    assert 0.0 <= ev.raw["overall"].accuracy <= 1.0


def test_the_train_verb_takes_features(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from controller.trialfile import write_trial
    from phrilab.cli import main

    root = tmp_path / "study"
    (root / "trials").mkdir(parents=True)
    for i in range(6):
        meta = {"participant": f"P{i % 3}", "condition": {"name": f"C{1 + i % 3}"}}
        write_trial(root / "trials" / f"t{i}.phtrial", records(10 + i), meta, RATE, {})
    out = tmp_path / "nofh.phm"
    args = ["train", "--data", str(root), "--out", str(out), "--epochs", "1", "--stride", "10"]
    assert main([*args, "--features", "v,f_int", "--json"]) == 0
    json.loads(capsys.readouterr().out)
    assert load_model(out).features == ("v_mps", "f_int_n")
    assert main(["evaluate", "--model", str(out), "--data", str(root), "--json"]) == 0
    assert "events" in json.loads(capsys.readouterr().out)
    assert main([*args[:4], str(tmp_path / "x.phm"), *args[5:], "--features", "v,grip"]) == 2
    assert "unknown feature 'grip'" in capsys.readouterr().err
