"""Training (analysis/training.py) and the train/evaluate/label verbs on a tiny synthetic study:
determinism, the Keras L2 definition, the saved model, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from analysis.datasets import DatasetConfig, LabelledTrial, build_dataset, labelled_trial
from analysis.training import (
    AugmentConfig,
    TrainConfig,
    build_network,
    fit,
    regularised_loss,
    save_model,
    train,
)
from controller.errors import InputError
from controller.mlp import load_model
from controller.subtask import CONTACT, DRIVING, IDLE
from controller.trialfile import write_trial
from controller.wire import TrialPhase, empty_records

torch = pytest.importorskip("torch")
RATE = 500.0


def records(seed: int, n: int = 700, d: int = 150, c: int = 450) -> np.ndarray:
    """Idle (sensor noise), Driving (F_h = F_int, moving), Contact (F_h > F_int, slow)."""
    rng = np.random.default_rng(seed)
    rec = empty_records(n)
    k = np.arange(n)
    rec["seq"] = k
    rec["t_s"] = k / RATE
    push = 8.0 + rng.uniform(-2, 2)
    rec["f_h_n"] = np.where(k >= d, push, 0.0) + np.where(k >= c, 6.0, 0.0)
    rec["f_int_n"] = np.where(k >= d, push, 0.0) - np.where(k >= c, 6.0, 0.0)
    rec["v_mps"] = np.where((k >= d) & (k < c), 0.03, 0.0) + np.where(k >= c, 0.002, 0.0)
    for name in ("f_h_n", "f_int_n", "v_mps"):
        scale = 0.002 if name == "v_mps" else 0.2
        rec[name] += rng.normal(0, scale, n)
    rec["truth"] = np.where(k >= c, CONTACT, np.where(k >= d, DRIVING, IDLE))
    rec["phase"] = np.where(k >= n - 50, TrialPhase.TARGET, TrialPhase.DRIVING)
    return rec


def trials(n: int = 8) -> list[LabelledTrial]:
    return [
        labelled_trial(
            records(i),
            key=f"t{i}",
            participant=f"P{i % 4}",
            condition=f"C{1 + i % 3}",
            rate_hz=RATE,
        )
        for i in range(n)
    ]


QUICK = TrainConfig(epochs=2, dataset=DatasetConfig(stride=10, transform="asinh"), seed=3)


def test_training_is_deterministic_for_a_seed() -> None:
    data = build_dataset(trials(), QUICK.dataset)
    a = fit(data, QUICK)
    b = fit(data, QUICK)
    assert all(np.array_equal(x, y) for x, y in zip(a.kernels, b.kernels, strict=True))
    assert all(np.array_equal(x, y) for x, y in zip(a.biases, b.biases, strict=True))
    assert a.to_bytes()[:8] == b"PHRIMLP\0" and a.history == b.history
    c = fit(data, TrainConfig(epochs=2, dataset=QUICK.dataset, seed=4))
    assert not np.array_equal(a.kernels[0], c.kernels[0])


def test_l2_is_the_keras_kernel_regulariser() -> None:
    torch.manual_seed(0)
    net = build_network(180, 75, 5, 0.0)
    kernels = [m.weight for m in net if isinstance(m, torch.nn.Linear)]
    x = torch.randn(64, 180)
    y = torch.randint(0, 3, (64,))
    loss = regularised_loss(net(x), y, kernels, 0.001)
    plain = torch.nn.functional.cross_entropy(net(x), y)
    penalty = 0.001 * sum(float((w.detach() ** 2).sum()) for w in kernels)
    assert float(loss.detach()) == pytest.approx(float(plain.detach()) + penalty, rel=1e-6)
    # Its gradient is that of the cross-entropy plus 2 * l2 * W (biases untouched) ...
    g_reg = torch.autograd.grad(loss, kernels[0])[0]
    g_ce = torch.autograd.grad(plain, kernels[0])[0]
    assert torch.allclose(g_reg, g_ce + 0.002 * kernels[0], atol=1e-7)
    # ... so one Adam step equals torch's coupled weight_decay = 2 * l2 on the kernels.
    nets = []
    for explicit in (True, False):
        torch.manual_seed(1)
        n = build_network(180, 75, 5, 0.0)
        ks = [m.weight for m in n if isinstance(m, torch.nn.Linear)]
        bs = [m.bias for m in n if isinstance(m, torch.nn.Linear)]
        if explicit:
            opt = torch.optim.Adam(n.parameters(), lr=1e-3, eps=1e-7)
            step_loss = regularised_loss(n(x), y, ks, 0.001)
        else:
            opt = torch.optim.Adam(
                [{"params": ks, "weight_decay": 0.002}, {"params": bs}], lr=1e-3, eps=1e-7
            )
            step_loss = torch.nn.functional.cross_entropy(n(x), y)
        opt.zero_grad()
        step_loss.backward()
        opt.step()
        nets.append(n)
    for p, q in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-7)


def test_glorot_uniform_kernels_and_zero_biases() -> None:
    torch.manual_seed(0)
    net = build_network(180, 75, 5, 0.1)
    lins = [m for m in net if isinstance(m, torch.nn.Linear)]
    assert [tuple(m.weight.shape) for m in lins] == [(75, 180)] + [(75, 75)] * 4 + [(3, 75)]
    first = lins[0].weight.detach().numpy()
    limit = np.sqrt(6.0 / (180 + 75))
    assert np.abs(first).max() <= limit and np.abs(first).max() > 0.95 * limit
    assert all(float(m.bias.detach().abs().max()) == 0.0 for m in lins)
    assert sum(isinstance(m, torch.nn.Dropout) for m in net) == 5


def test_saved_model_carries_its_data_and_its_validation(tmp_path: Path) -> None:
    config = TrainConfig(epochs=4, dataset=DatasetConfig(stride=2, transform="asinh"), seed=3)
    data = build_dataset(trials(), config.dataset)
    trained = fit(data, config)
    path = save_model(trained, tmp_path / "m.phm")
    model = load_model(path, rate_hz=RATE)
    assert model.fingerprint == data.fingerprint and model.transform == "asinh"
    training = model.header["training"]
    assert training["best_epoch"] == trained.best_epoch and training["config"]["l2"] == 0.001
    # Validation accuracy in the header = the saved model (numpy) on the raw validation windows.
    raw = data.validation.raw(np.arange(len(data.validation))).reshape(-1, 180)
    pred = np.argmax(model.forward(raw), axis=1)
    acc = float((pred == data.validation.labels).mean())
    assert model.header["validation"]["accuracy"] == pytest.approx(acc, abs=1e-3)
    assert acc > 0.9  # a few epochs learn these separable classes
    with pytest.raises(InputError, match="never overwritten"):
        save_model(trained, path)


def test_augmentation_gains() -> None:
    aug = AugmentConfig(v_gain=(1.0, 4.0), f_gain=(0.5, 2.0), flip=1.0)
    g = aug.gains(np.random.default_rng(0), np.array([IDLE, DRIVING, CONTACT] * 100))
    assert (np.abs(g[:, 0]) >= 1.0).all() and (np.abs(g[:, 0]) <= 4.0).all()
    assert np.array_equal(g[:, 1], g[:, 2])  # one factor for both forces
    assert (g[2::3] > 0).all() and (g[0::3] < 0).all()  # Contact is never flipped
    with pytest.raises(InputError, match="low <= high"):
        AugmentConfig(v_gain=(2.0, 1.0))
    assert AugmentConfig().offsets(np.random.default_rng(0), 5) is None
    off = AugmentConfig(f_offset_n=0.3).offsets(np.random.default_rng(0), 4000)
    assert off is not None and (off[:, 0] == 0).all()  # velocity untouched
    assert abs(off[:, 1].std() - 0.3) < 0.02 and abs(np.corrcoef(off[:, 1], off[:, 2])[0, 1]) < 0.1
    data = build_dataset(trials(4), QUICK.dataset)
    idx = np.arange(5)
    shifted, _ = data.train.batch(idx, None, np.tile([0.0, 1.0, -1.0], (5, 1)))
    expect = data.train.normalise(data.train.raw(idx) + np.array([0.0, 1.0, -1.0]))
    assert np.array_equal(shifted, expect)


def test_bad_hyper_parameters_are_refused() -> None:
    with pytest.raises(InputError, match="dropout"):
        TrainConfig(dropout=1.0)
    with pytest.raises(InputError, match="learning rate"):
        TrainConfig(lr=0.0)
    with pytest.raises(InputError, match="no windows of class"):
        train(
            [
                labelled_trial(
                    records(i, c=10_000), key=f"x{i}", participant="P", condition="C1", rate_hz=RATE
                )
                for i in range(3)
            ],
            QUICK,
        )


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    root = tmp_path / "study"
    (root / "trials").mkdir(parents=True)
    for i in range(6):
        meta = {"participant": f"P{i % 3}", "condition": {"name": f"C{1 + i % 3}"}}
        write_trial(root / "trials" / f"t{i}.phtrial", records(10 + i), meta, RATE, {})
    return root


def test_train_evaluate_and_label_verbs(
    folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from phrilab.cli import main

    out = tmp_path / "m.phm"
    args = ["train", "--data", str(folder), "--out", str(out), "--epochs", "1", "--stride", "10"]
    assert main([*args, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["epochs_run"] == 1 and out.exists()
    assert main(args) == 2  # never overwrites
    assert "never overwritten" in capsys.readouterr().err
    assert main(["evaluate", "--model", str(out), "--data", str(folder), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["raw"]["by_condition"].keys() == {"C1", "C2", "C3"}
    assert main(["evaluate", "--source", "rules", "--data", str(folder)]) == 0
    assert "rules: processed labels" in capsys.readouterr().out
    assert main(["label", "--data", str(folder), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["errors_ms"]["contact"]["n"] == 6
    assert abs(report["errors_ms"]["contact"]["median"]) <= 20


def test_verbs_refuse_bad_input(
    folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from phrilab.cli import main

    bad = folder / "trials" / "t0.phtrial"
    bad.write_bytes(bad.read_bytes()[:100])  # truncated: its header is cut
    out = tmp_path / "m.phm"
    assert main(["train", "--data", str(folder), "--out", str(out), "--epochs", "1"]) == 2
    assert "truncated header" in capsys.readouterr().err and not out.exists()
    other = tmp_path / "other.phm"
    other.write_bytes(b"PHRIMLP\0" + (2).to_bytes(4, "little") + bytes(8))
    assert main(["evaluate", "--model", str(other), "--data", str(folder)]) == 2
    assert "model format version 2" in capsys.readouterr().err


def test_bench_infer_reports_both_paths(capsys: pytest.CaptureFixture[str]) -> None:
    from phrilab.cli import main

    assert main(["bench", "infer", "--windows", "200", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["numpy_us"].keys() == {"p50", "p99"} and out["torch_us"].keys() == {"p50", "p99"}
    assert out["speedup_p50"] == pytest.approx(out["torch_us"]["p50"] / out["numpy_us"]["p50"])
    assert 0 < out["numpy_us"]["p50"] <= out["numpy_us"]["p99"]


def test_train_register_stores_and_activates_the_model(
    folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sqlalchemy import create_engine, select
    from sqlalchemy.orm import Session

    from phrilab.cli import main
    from server.models import ClassifierModel

    url = f"sqlite:///{tmp_path / 'reg.db'}"
    out = tmp_path / "reg.phm"
    args = [
        "train",
        "--data",
        str(folder),
        "--out",
        str(out),
        "--epochs",
        "1",
        "--stride",
        "10",
        "--register",
        "--activate",
        "--name",
        "tiny",
        "--database-url",
        url,
        "--json",
    ]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["registry"]["active"] is True
    engine = create_engine(url)
    with Session(engine) as s:
        row = s.scalars(select(ClassifierModel)).one()
        assert row.name == "tiny" and row.active and row.data == out.read_bytes()
        assert row.metrics is not None and "accuracy" in row.metrics
    engine.dispose()
    assert (
        main(["train", "--data", str(folder), "--out", str(tmp_path / "x.phm"), "--activate"]) == 2
    )
    assert "--activate needs --register" in capsys.readouterr().err
