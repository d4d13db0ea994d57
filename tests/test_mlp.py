"""The classifier model file, its validation, numpy inference and MlpSource (controller/mlp.py).

The file layout is checked against an independent writer (struct + json here), inference
against torch, batch invariance bit for bit."""

from __future__ import annotations

import hashlib
import json
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.errors import InputError
from controller.mlp import (
    BLOCK_ROWS,
    MlpSource,
    encode_model,
    load_model,
    model_from_bytes,
    write_model,
)
from controller.sources import FEATURES, Observation
from controller.subtask import IDLE, NAMES

SHAPES = [(180, 75)] + [(75, 75)] * 4 + [(75, 3)]
MEAN = np.array([0.02, 10.0, 12.0])
STD = np.array([0.03, 12.0, 14.0])


def weights(seed: int = 0, shapes: list[tuple[int, int]] | None = None) -> tuple[list, list]:
    rng = np.random.default_rng(seed)
    ks, bs = [], []
    for n_in, n_out in shapes or SHAPES:
        a = np.sqrt(6.0 / (n_in + n_out))
        ks.append(rng.uniform(-a, a, (n_in, n_out)).astype(np.float32))
        bs.append(rng.normal(0.0, 0.1, n_out).astype(np.float32))
    return ks, bs


def model_bytes(seed: int = 0, **kw: Any) -> bytes:
    ks, bs = weights(seed)
    created = {"created": "2026-01-01T00:00:00+00:00"}  # the same bytes on every call
    args: dict[str, Any] = {
        "mean": MEAN,
        "std": STD,
        "window": 60,
        "rate_hz": 500.0,
        "info": created,
    }
    args.update(kw)
    return encode_model(ks, bs, **args)


def craft(header: dict[str, Any], data: bytes, version: int = 1) -> bytes:
    """A model file written by hand (no validation): magic, version, header length, JSON."""
    body = json.dumps(header).encode()
    return b"PHRIMLP\0" + struct.pack("<II", version, len(body)) + body + data


def split(raw: bytes) -> tuple[dict[str, Any], bytes]:
    (hlen,) = struct.unpack_from("<I", raw, 12)
    return json.loads(raw[16 : 16 + hlen]), raw[16 + hlen :]


def raw_windows(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 60, 3)) * STD + MEAN).reshape(n, 180)


def test_round_trip_keeps_weights_and_header(tmp_path: Path) -> None:
    ks, bs = weights(3)
    data = encode_model(
        ks,
        bs,
        mean=MEAN,
        std=STD,
        window=60,
        rate_hz=500.0,
        info={"training": {"fingerprint": "abc"}},
    )
    path = write_model(tmp_path / "m.phm", data)
    m = load_model(path, rate_hz=500.0)
    assert all(np.array_equal(a, b) for a, b in zip(m.kernels, ks, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(m.biases, bs, strict=True))
    assert m.window == 60 and m.rate_hz == 500.0 and m.fingerprint == "abc"
    assert m.sha256 == hashlib.sha256(data).hexdigest()
    assert m.header["features"] == list(FEATURES) and m.header["classes"] == list(NAMES)
    assert np.allclose(m.mean, MEAN) and np.allclose(m.std, STD)
    assert m.header["software_version"] and m.header["created"]


def test_layout_is_magic_version_header_then_float32_weights() -> None:
    data = model_bytes(4)
    assert data[:8] == b"PHRIMLP\0"
    version, hlen = struct.unpack_from("<II", data, 8)
    assert version == 1 and (16 + hlen) % 64 == 0
    header, blob = split(data)
    ks, bs = weights(4)
    first = header["arrays"][0]
    w0 = np.frombuffer(blob, "<f4", count=180 * 75, offset=first["offset"]).reshape(180, 75)
    assert np.array_equal(w0, ks[0])
    assert header["data"]["sha256"] == hashlib.sha256(blob).hexdigest()


def _mutate(change: Any) -> bytes:
    header, blob = split(model_bytes())
    change(header)
    return craft(header, blob)


def _corrupt_weight(header: dict[str, Any], blob: bytes) -> bytes:
    arr = bytearray(blob)
    arr[0:4] = struct.pack("<f", float("nan"))
    header["data"]["sha256"] = hashlib.sha256(bytes(arr)).hexdigest()
    return craft(header, bytes(arr))


def _bad(case: str) -> bytes:
    good = model_bytes()
    header, blob = split(good)
    if case == "magic":
        return b"NOTAMODEL" + good[9:]
    if case == "version":
        return good[:8] + struct.pack("<I", 2) + good[12:]
    if case == "truncated header":
        return good[:40]
    if case == "truncated weights":
        return good[:-7]
    if case == "trailing bytes":
        return good + b"\0" * 4
    if case == "corrupt weights":
        return good[:-1] + bytes([good[-1] ^ 0xFF])
    if case == "nan weight":
        return _corrupt_weight(header, blob)
    if case == "not json":
        return craft({}, b"")[:16] + b"{not json" + b" " * 20
    mutations = {
        "features": lambda h: h.update(features=["f_h_n", "f_int_n", "v_mps"]),
        "classes": lambda h: h.update(classes=["idle", "contact", "driving"]),
        "window": lambda h: h.update(window=50),
        "std zero": lambda h: h["normalisation"].update(std=[0.03, 0.0, 14.0]),
        "transform": lambda h: h["normalisation"].update(transform="log"),
        "chain": lambda h: h["layers"][2].update({"in": 74}),
        "activation": lambda h: h["layers"][-1].update(activation="relu"),
        "shape": lambda h: h["arrays"][0].update(shape=[75, 180]),
        "format": lambda h: h.update(format="keras"),
    }
    return _mutate(mutations[case])


@pytest.mark.parametrize(
    "case, message",
    [
        ("magic", "not a phrilab model file"),
        ("version", "model format version 2"),
        ("truncated header", "truncated"),
        ("truncated weights", "truncated model file (weights"),
        ("trailing bytes", "unexpected bytes"),
        ("corrupt weights", "SHA-256 mismatch"),
        ("nan weight", "NaN or Inf"),
        ("not json", "corrupt model header"),
        ("features", "features"),
        ("classes", "classes"),
        ("window", "layer 0 takes 180 inputs, a 50-sample window of 3 features gives 150"),
        ("std zero", "std > 0"),
        ("transform", "unknown feature transform"),
        ("chain", "layer 2 takes 74 inputs"),
        ("activation", "activation must be 'softmax'"),
        ("shape", "expected [180, 75]"),
        ("format", "not a phrilab-mlp header"),
    ],
)
def test_every_bad_file_is_one_clear_input_error(case: str, message: str) -> None:
    with pytest.raises(InputError, match=re.escape(message)) as err:
        model_from_bytes(_bad(case), "m.phm")
    assert "\n" not in str(err.value) and str(err.value).startswith("m.phm: ")


def test_a_model_is_refused_at_another_rate(tmp_path: Path) -> None:
    path = write_model(tmp_path / "m.phm", model_bytes())
    load_model(path, rate_hz=500.0)
    with pytest.raises(InputError, match="trained at 500 Hz, the loop runs at 1000 Hz"):
        load_model(path, rate_hz=1000.0)


def test_last_layer_must_give_three_classes() -> None:
    ks, bs = weights(0, [(180, 75), (75, 4)])
    with pytest.raises(InputError, match="4 outputs, not 3 classes"):
        encode_model(ks, bs, mean=MEAN, std=STD, window=60, rate_hz=500.0)


def test_missing_or_foreign_files_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read model file"):
        load_model(tmp_path / "none.phm")
    foreign = tmp_path / "x.phm"
    foreign.write_bytes(b"\x80\x04\x95 pickle or anything else")
    with pytest.raises(InputError, match="bad magic"):
        load_model(foreign)


def test_model_files_are_never_overwritten(tmp_path: Path) -> None:
    path = write_model(tmp_path / "m.phm", model_bytes(1))
    with pytest.raises(InputError, match="never overwritten"):
        write_model(path, model_bytes(2))
    assert load_model(path).sha256 == hashlib.sha256(model_bytes(1)).hexdigest()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.phm"]  # no temporary left


@pytest.mark.parametrize("transform", ["standard", "asinh"])
def test_numpy_matches_torch_on_ten_thousand_windows(transform: str) -> None:
    torch = pytest.importorskip("torch")
    from analysis.training import torch_reference

    scale = np.array([1e-3, 0.5, 0.5]) if transform == "asinh" else None
    mean, std = (
        (np.array([0.5, 2.0, 2.5]), np.array([1.5, 2.1, 1.7])) if scale is not None else (MEAN, STD)
    )
    m = model_from_bytes(model_bytes(5, mean=mean, std=std, transform=transform, scale=scale))
    x = raw_windows(10_000, seed=2)
    ours = m.forward(x)
    with torch.no_grad():
        theirs = torch_reference(m)(torch.from_numpy(x.astype(np.float32))).numpy()
    assert np.abs(ours - theirs).max() < 1e-5
    assert np.allclose(ours.sum(axis=1), 1.0)
    assert (np.argmax(ours, 1) == np.argmax(theirs, 1)).mean() > 0.999  # ties aside


def test_blocked_forward_is_batch_invariant_bit_for_bit() -> None:
    m = model_from_bytes(model_bytes(6))
    x = raw_windows(70, seed=3)
    full = m.forward(x, batch_invariant=True)
    for lo, hi in [(0, 1), (5, 6), (69, 70), (3, 20), (16, 33), (0, 70), (31, 48)]:
        assert np.array_equal(m.forward(x[lo:hi], batch_invariant=True), full[lo:hi])
    fast = m.forward(x)  # another summation order: equal to rounding only
    assert np.abs(fast - full).max() < 1e-12


def obs_at(rows: np.ndarray, k: int) -> Observation:
    """Observation of cycle k for rows with per-row signals (rows: (B, T, 3))."""
    b = rows.shape[0]
    return Observation(
        t_s=np.full(b, k / 500.0),
        x_m=np.zeros(b),
        v_mps=rows[:, k, 0].copy(),
        f_int_n=rows[:, k, 1].copy(),
        f_h_n=rows[:, k, 2].copy(),
        truth=np.full(b, -1, dtype=np.int8),
    )


def run_source(src: MlpSource, sig: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    probs, raw, valid = [], [], []
    for k in range(sig.shape[1]):
        src.update(obs_at(sig, k))
        probs.append(src.probs.copy())
        raw.append(src.raw.copy())
        valid.append(src.valid.copy())
    return np.stack(probs, 1), np.stack(raw, 1), np.stack(valid, 1)


def test_source_row_alone_equals_row_in_a_batch() -> None:
    m = model_from_bytes(model_bytes(7))
    rng = np.random.default_rng(4)
    b = BLOCK_ROWS + 3
    sig = rng.normal(size=(b, 90, 3)) * STD + MEAN
    batch = run_source(MlpSource(m, b, batch_invariant=True), sig)
    for row in (0, 7, b - 1):
        alone = run_source(MlpSource(m, 1, batch_invariant=True), sig[row : row + 1])
        for got, want in zip(alone, batch, strict=True):
            assert np.array_equal(got[0], want[row])
    # The real-time path (B = 1, no blocks) agrees to rounding and gives the same labels here.
    fast = run_source(MlpSource(m, 1), sig[:1])
    assert np.abs(fast[0][0] - batch[0][0]).max() < 1e-6
    assert np.array_equal(fast[1][0], batch[1][0])


def test_subnormal_weights_are_flushed_on_the_real_time_path() -> None:
    # L2 decay leaves dead units' weights at 1e-40 (subnormal float32): the B = 1 float32 path
    # zeroes them (the CPU's slow path otherwise); the output must not change.
    ks, bs = weights(8)
    rng = np.random.default_rng(9)
    for k in ks:
        dead = rng.random(k.shape) < 0.2
        k[dead] = rng.uniform(1e-44, 1e-39, dead.sum()).astype(np.float32)
    m = model_from_bytes(encode_model(ks, bs, mean=MEAN, std=STD, window=60, rate_hz=500.0))
    tiny = np.finfo(np.float32).tiny
    assert any(((np.abs(k) < tiny) & (k != 0)).any() for k in ks)  # the file holds them
    sig = rng.normal(size=(1, 80, 3)) * STD + MEAN
    src = MlpSource(m, 1)
    for table in src._runner.tables:
        assert table.dtype == np.float32
        assert not ((np.abs(table) < tiny) & (table != 0)).any()
    fast = run_source(src, sig)
    exact = run_source(MlpSource(m, 1, batch_invariant=True), sig)  # float64 path, untouched
    assert np.abs(fast[0] - exact[0]).max() < 1e-6
    assert np.array_equal(fast[1], exact[1])


@pytest.mark.parametrize("batch_invariant", [False, True])
def test_source_is_valid_idle_until_the_window_is_full(batch_invariant: bool) -> None:
    m = model_from_bytes(model_bytes(8))
    rng = np.random.default_rng(5)
    sig = rng.normal(size=(2, 80, 3)) * STD * 3 + MEAN
    src = MlpSource(m, 2, batch_invariant=batch_invariant)
    probs, raw, valid = run_source(src, sig)
    assert valid.all()
    assert (raw[:, :59] == IDLE).all() and (probs[:, :59] == [1, 0, 0]).all()
    window = sig[:, 20:80].reshape(2, 180)  # the window ending at the last cycle
    want = m.forward(window, batch_invariant=True).astype(np.float32)
    assert np.abs(probs[:, -1] - want).max() < 1e-6
    assert not (raw[:, 59:] == IDLE).all()  # the model's own labels once full
    src.reset(np.array([1]))
    src.update(obs_at(sig, 0))
    assert src.raw[1] == IDLE and src.window.count.tolist() == [81, 1]


@pytest.mark.parametrize("batch", [1, 3])
def test_a_non_finite_sample_invalidates_the_row_while_in_the_window(batch: int) -> None:
    m = model_from_bytes(model_bytes(9))
    rng = np.random.default_rng(6)
    sig = rng.normal(size=(batch, 200, 3)) * STD + MEAN
    sig[0, 100, 2] = np.nan
    _, raw, valid = run_source(MlpSource(m, batch, batch_invariant=batch > 1), sig)
    assert not valid[0, 100:160].any() and valid[0, :100].all() and valid[0, 160:].all()
    assert (raw[0, 100:160] == -1).all()
    if batch > 1:
        assert valid[1:].all()  # other rows never see it


class Warmed(MlpSource):
    """The real-time source with its cache-warming dry run after every update (as the
    controller's timer calls it before each cycle); counts the runs that happened."""

    def __init__(self, *a: Any) -> None:
        super().__init__(*a)
        self.runs = 0
        inner = self._runner.run

        def counted(x: np.ndarray) -> np.ndarray:
            self.runs += 1
            return inner(x)

        self._runner.run = counted  # type: ignore[method-assign]

    def update(self, obs: Observation) -> None:
        super().update(obs)
        before = (self.probs.copy(), self.raw.copy(), self.valid.copy())
        runs = self.runs
        self.warm()
        self.warm_runs = getattr(self, "warm_runs", 0) + self.runs - runs
        for got, want in zip((self.probs, self.raw, self.valid), before, strict=True):
            assert np.array_equal(got, want)  # the dry run changes no output


def test_warm_changes_nothing_and_skips_windows_not_fully_finite() -> None:
    m = model_from_bytes(model_bytes(11))
    rng = np.random.default_rng(12)
    sig = rng.normal(size=(1, 300, 3)) * STD + MEAN
    sig[0, 150, 1] = np.inf  # a bad sample: windows 150..209 hold it
    plain = run_source(MlpSource(m, 1), sig)
    src = Warmed(m, 1)
    warmed = run_source(src, sig)
    for got, want in zip(warmed, plain, strict=True):
        assert np.array_equal(got, want)  # bit for bit: the dry run leaves no trace
    # ran on full, finite windows only: cycles 59..149 and 210..299
    assert src.warm_runs == (150 - 59) + (300 - 210)
    batch = MlpSource(m, 2, batch_invariant=True)
    batch.warm()  # studies never warm: nothing to do for a batch
    assert (batch.raw == IDLE).all()


def test_describe_names_the_model() -> None:
    m = model_from_bytes(model_bytes(10), "m.phm")
    d = MlpSource(m, 1).describe()
    assert d["source"] == "mlp" and d["sha256"] == m.sha256 and d["window"] == 60
