"""The subtask classifier in the controller: the model file, its validation, numpy inference.

The network (paper Sec. 2.5): the last `window` samples of (v, F_int, F_h), oldest first and
flattened time-major (the (60, 3) window of `SignalWindow.view()` -> 180 inputs; a model may use
a subset of the features, named in its header, for the paper's feature ablation), normalised per
feature with the training statistics, then 5 hidden layers of 75 ReLU units and a softmax over
(Idle, Driving, Contact). Trained with torch (`analysis.training`), run here with numpy only.

Model file (`.phm`), little-endian:

    offset 0   b"PHRIMLP\\0"                magic (8 bytes)
           8   uint32 format version (1)
          12   uint32 header length H
          16   header: UTF-8 JSON, padded with spaces so the weights start at a multiple of 64
           D   weights: float32 arrays back to back, in header["arrays"] order (kernel (in, out)
               then bias (out,) of each layer); header["data"] gives their bytes and SHA-256

The header says everything needed to use the model safely: feature order, window length,
sample rate, class names, normalisation mean/std, layer shapes and activations, the training
data's fingerprint, validation metrics, software version, creation time. `load_model` checks
all of it and refuses anything else with one `InputError` line.

    from controller.mlp import MlpSource, load_model
    model = load_model("model.phm", rate_hz=500.0)
    source = MlpSource(model, batch=1)          # a SubtaskSource for the loop
    probs = model.forward(windows.reshape(-1, 180))

Inference runs in float64 with the normalisation folded into the first layer and each bias
folded into its kernel (an extra input fixed at 1): two numpy calls per layer, preallocated.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

import numpy as np

from controller import __version__
from controller.errors import InputError
from controller.sources import FEATURES, Observation, SignalWindow, SubtaskSource
from controller.subtask import IDLE, N_CLASSES, NAMES

MAGIC: Final = b"PHRIMLP\0"
FORMAT_VERSION: Final = 1
SUFFIX: Final = ".phm"
FORMAT_NAME: Final = "phrilab-mlp"
BLOCK_ROWS: Final = 16
"""Rows per matmul in the batch-invariant path (a row's result never depends on its batch)."""
_ALIGN = 64
_PREFIX = struct.Struct("<8sII")
_MAX_HEADER = 1 << 24  # 16 MiB: any real header is a few kB
_RATE_TOL = 1e-9


# ---------------------------------------------------------------------------------- file


def encode_model(
    kernels: list[np.ndarray],
    biases: list[np.ndarray],
    *,
    mean: np.ndarray,
    std: np.ndarray,
    window: int,
    rate_hz: float,
    transform: str = "standard",
    scale: np.ndarray | None = None,
    info: dict[str, Any] | None = None,
    features: tuple[str, ...] = FEATURES,
) -> bytes:
    """The bytes of a model file.

    kernels[i]: (in_i, out_i) float32 (Keras layout: y = x W + b); biases[i]: (out_i,).
    features: the window's features, a subset of FEATURES in FEATURES order.
    mean, std: one per feature, of the transformed features (see `feature_transform`).
    `info` goes into the header
    as is (training fingerprint, hyper-parameters, validation metrics, ...); it must be
    JSON-serialisable without NaN.
    """
    if len(kernels) != len(biases) or not kernels:
        raise InputError("a model needs one bias per kernel and at least one layer")
    arrays: list[dict[str, Any]] = []
    blobs: list[bytes] = []
    offset = 0
    layers = []
    for i, (w, b) in enumerate(zip(kernels, biases, strict=True)):
        w32 = np.ascontiguousarray(w, dtype="<f4")
        b32 = np.ascontiguousarray(b, dtype="<f4")
        last = i == len(kernels) - 1
        layers.append(
            {
                "in": int(w32.shape[0]),
                "out": int(w32.shape[1]),
                "activation": "softmax" if last else "relu",
            }
        )
        for name, arr in ((f"kernel{i}", w32), (f"bias{i}", b32)):
            raw = arr.tobytes()
            arrays.append({"name": name, "shape": list(arr.shape), "offset": offset})
            blobs.append(raw)
            offset += len(raw)
    data = b"".join(blobs)
    header = {
        "format": FORMAT_NAME,
        "features": list(features),
        "window": int(window),
        "rate_hz": float(rate_hz),
        "classes": list(NAMES),
        "normalisation": {
            "transform": transform,
            **(
                {"scale": [float(x) for x in np.asarray(scale, dtype=float)]}
                if scale is not None
                else {}
            ),
            "mean": [float(x) for x in np.asarray(mean, dtype=float)],
            "std": [float(x) for x in np.asarray(std, dtype=float)],
        },
        "layers": layers,
        "arrays": arrays,
        "data": {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()},
        "software_version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        **(info or {}),
    }
    try:
        body = json.dumps(header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    except ValueError as exc:
        raise InputError(f"model header is not valid JSON: {exc}") from None
    body += b" " * ((-(_PREFIX.size + len(body))) % _ALIGN)
    model_bytes = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(body)) + body + data
    model_from_bytes(model_bytes, "new model")  # never write what load_model would refuse
    return model_bytes


def write_model(path: str | Path, data: bytes) -> Path:
    """Write model bytes atomically (temporary file, fsync, hard link): never overwrites."""
    final = Path(path)
    if final.exists():
        raise InputError(f"{final} exists: model files are never overwritten")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.part")
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, final)
        except FileExistsError:
            raise InputError(f"{final} exists: model files are never overwritten") from None
    finally:
        tmp.unlink(missing_ok=True)
    return final


def load_model(path: str | Path, rate_hz: float | None = None) -> MlpModel:
    """Read and validate a model file; `rate_hz` (if given) must be the model's rate."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read model file {p}: {exc.strerror or exc}") from None
    return model_from_bytes(data, str(p), rate_hz)


def model_from_bytes(data: bytes, name: str = "model", rate_hz: float | None = None) -> MlpModel:
    """Validate model file bytes (from a file or the model registry) -> MlpModel."""
    if len(data) < _PREFIX.size or data[:8] != MAGIC:
        raise InputError(f"{name}: not a phrilab model file (bad magic)")
    _, version, hlen = _PREFIX.unpack_from(data)
    if version != FORMAT_VERSION:
        raise InputError(
            f"{name}: model format version {version}, this phrilab reads {FORMAT_VERSION}"
        )
    if hlen > _MAX_HEADER or _PREFIX.size + hlen > len(data):
        raise InputError(f"{name}: truncated model file (header incomplete)")
    try:
        header = json.loads(data[_PREFIX.size : _PREFIX.size + hlen].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError(f"{name}: corrupt model header") from None
    except RecursionError:  # a header nested thousands deep: no real model's
        raise InputError(f"{name}: corrupt model header (nested too deep)") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise InputError(f"{name}: header is not a {FORMAT_NAME} header")
    blob = memoryview(data)[_PREFIX.size + hlen :]
    return _build(header, blob, name, hashlib.sha256(data).hexdigest(), rate_hz)


def _get(header: dict[str, Any], key: str, kind: type | tuple[type, ...], name: str) -> Any:
    value = header.get(key)
    if not isinstance(value, kind) or isinstance(value, bool):
        raise InputError(f"{name}: header field {key!r} is missing or malformed")
    return value


def _build(
    header: dict[str, Any], blob: memoryview, name: str, sha256: str, rate_hz: float | None
) -> MlpModel:
    listed = _get(header, "features", list, name)
    features = tuple(f for f in FEATURES if f in listed)
    if tuple(listed) != features or not features:
        raise InputError(
            f"{name}: model features {listed} are not a subset of the controller's "
            f"{list(FEATURES)} in that order"
        )
    n_feat = len(features)
    classes = _get(header, "classes", list, name)
    if tuple(classes) != NAMES:
        raise InputError(f"{name}: model classes {classes} differ from {list(NAMES)}")
    window = _get(header, "window", int, name)
    if not 1 <= window <= 100_000:
        raise InputError(f"{name}: window length {window} is out of range")
    rate = float(_get(header, "rate_hz", (int, float), name))
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(f"{name}: sample rate {rate!r} is not a positive rate")
    if rate_hz is not None and abs(rate - float(rate_hz)) > _RATE_TOL * max(rate, 1.0):
        raise InputError(
            f"{name}: model was trained at {rate:g} Hz, the loop runs at {float(rate_hz):g} Hz "
            f"(its {window}-sample window would span {window / float(rate_hz) * 1000:.0f} ms "
            f"instead of {window / rate * 1000:.0f} ms): train a model at {float(rate_hz):g} Hz"
        )
    norm = _get(header, "normalisation", dict, name)
    try:
        mean = np.array(norm["mean"], dtype=float)
        std = np.array(norm["std"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{name}: normalisation statistics are malformed") from None
    if mean.shape != (n_feat,) or std.shape != (n_feat,):
        raise InputError(f"{name}: normalisation needs one mean and std per feature")
    if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std > 0).all()):
        raise InputError(f"{name}: normalisation statistics must be finite with std > 0")
    transform = norm.get("transform", "standard")
    scale = None
    if transform == "asinh":
        try:
            scale = np.array(norm["scale"], dtype=float)
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{name}: the asinh transform needs a scale per feature") from None
        if scale.shape != (n_feat,) or not (np.isfinite(scale).all() and (scale > 0).all()):
            raise InputError(f"{name}: the asinh transform needs a finite scale > 0 per feature")
    elif transform != "standard":
        raise InputError(f"{name}: unknown feature transform {transform!r} (standard, asinh)")
    layers = _get(header, "layers", list, name)
    arrays = _get(header, "arrays", list, name)
    data_info = _get(header, "data", dict, name)
    n_bytes = data_info.get("bytes")
    if not isinstance(n_bytes, int) or len(blob) < n_bytes:
        raise InputError(f"{name}: truncated model file (weights incomplete)")
    if len(blob) > n_bytes:
        raise InputError(f"{name}: {len(blob) - n_bytes} unexpected bytes after the weights")
    if hashlib.sha256(blob).hexdigest() != data_info.get("sha256"):
        raise InputError(f"{name}: weights are corrupt (SHA-256 mismatch)")
    if not layers or len(arrays) != 2 * len(layers):
        raise InputError(f"{name}: layer list and weight arrays do not match")
    kernels, biases = [], []
    width = window * n_feat
    for i, layer in enumerate(layers):
        if not isinstance(layer, dict):
            raise InputError(f"{name}: layer {i} is malformed")
        want = "softmax" if i == len(layers) - 1 else "relu"
        if layer.get("activation") != want:
            raise InputError(f"{name}: layer {i} activation must be {want!r}")
        n_in, n_out = layer.get("in"), layer.get("out")
        if n_in != width:
            given = (
                f"a {window}-sample window of {n_feat} features gives {width}"
                if i == 0
                else f"the previous layer gives {width}"
            )
            raise InputError(f"{name}: layer {i} takes {n_in} inputs, {given}")
        if not isinstance(n_out, int) or n_out < 1:
            raise InputError(f"{name}: layer {i} output width {n_out!r} is invalid")
        pair = []
        for arr, shape in ((arrays[2 * i], (n_in, n_out)), (arrays[2 * i + 1], (n_out,))):
            pair.append(_array(arr, shape, blob, name))
        kernels.append(pair[0])
        biases.append(pair[1])
        width = n_out
    if width != N_CLASSES:
        raise InputError(f"{name}: the last layer gives {width} outputs, not {N_CLASSES} classes")
    return MlpModel(
        header=header,
        kernels=tuple(kernels),
        biases=tuple(biases),
        mean=mean,
        std=std,
        window=window,
        rate_hz=rate,
        transform=transform,
        scale=scale,
        sha256=sha256,
        name=name,
        features=features,
    )


def _array(spec: Any, shape: tuple[int, ...], blob: memoryview, name: str) -> np.ndarray:
    if not isinstance(spec, dict) or list(spec.get("shape", [])) != list(shape):
        got = spec.get("shape") if isinstance(spec, dict) else spec
        raise InputError(f"{name}: weight array has shape {got}, expected {list(shape)}")
    offset = spec.get("offset")
    size = int(np.prod(shape)) * 4
    if not isinstance(offset, int) or offset < 0 or offset + size > len(blob):
        raise InputError(f"{name}: weight array {spec.get('name')!r} lies outside the file")
    arr = np.frombuffer(blob, dtype="<f4", count=size // 4, offset=offset).reshape(shape).copy()
    if not np.isfinite(arr).all():
        raise InputError(f"{name}: weight array {spec.get('name')!r} holds NaN or Inf")
    return arr


# ---------------------------------------------------------------------------------- model

TRANSFORMS: Final = ("standard", "asinh")


def feature_transform(x: np.ndarray, transform: str, scale: np.ndarray | None) -> np.ndarray:
    """g(x) per feature (last axis = the model's features): identity ("standard"), or
    asinh(x / scale), linear below the scale and logarithmic above it, so a 0.3 N tremor and a
    40 N push both stay visible after standardising."""
    if transform == "standard":
        return np.asarray(x, dtype=np.float64)
    if transform == "asinh" and scale is not None:
        return np.arcsinh(np.asarray(x, dtype=np.float64) / scale)
    raise InputError(f"unknown feature transform {transform!r} (or no scale for asinh)")


@dataclass(frozen=True, eq=False)
class MlpModel:
    """A validated classifier. kernels[i]: (in, out) float32, biases[i]: (out,) float32."""

    header: dict[str, Any]
    kernels: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    mean: np.ndarray  # (n_features,) per feature (of the transformed feature), features order
    std: np.ndarray  # (n_features,)
    window: int  # samples per window
    rate_hz: float  # sample rate it was trained at
    sha256: str  # of the whole file, hex
    name: str = "model"
    transform: str = "standard"  # feature transform before standardising (feature_transform)
    scale: np.ndarray | None = None  # (n_features,) asinh scale per feature
    features: tuple[str, ...] = FEATURES  # the window's features, a subset of FEATURES
    tables: tuple[np.ndarray, ...] = field(init=False, repr=False)
    """Per layer, (in + 1, out) float64: the kernel with its bias as the last row; the first
    folds the standardisation (g(x) - mean) / std in."""
    inv_scale: np.ndarray | None = field(init=False, repr=False)
    """(window * n_features,) 1 / scale, time-major, for the asinh transform; None for standard."""

    def __post_init__(self) -> None:
        n_feat = len(self.features)
        inv = np.tile(1.0 / self.std, self.window)  # time-major: feature fastest
        mu = np.tile(self.mean, self.window)
        tables = []
        for i, (w, b) in enumerate(zip(self.kernels, self.biases, strict=True)):
            w64 = w.astype(np.float64)
            b64 = b.astype(np.float64)
            if i == 0:
                assert w64.shape[0] == self.window * n_feat
                w64 = w64 * inv[:, None]
                b64 = b64 - mu @ w64
            tables.append(np.ascontiguousarray(np.vstack([w64, b64[None, :]])))
        object.__setattr__(self, "tables", tuple(tables))
        inv_scale = None if self.scale is None else np.tile(1.0 / self.scale, self.window)
        object.__setattr__(self, "inv_scale", inv_scale)

    @property
    def n_inputs(self) -> int:
        return self.window * len(self.features)

    @property
    def fingerprint(self) -> str | None:
        """Training-data fingerprint from the header (None if the file has none)."""
        value = self.header.get("training", {}).get("fingerprint")
        return value if isinstance(value, str) else None

    def describe(self) -> dict[str, Any]:
        return {
            "model": self.name,
            "sha256": self.sha256,
            "window": self.window,
            "rate_hz": self.rate_hz,
            "fingerprint": self.fingerprint,
            "features": list(self.features),
        }

    def forward(self, x: np.ndarray, *, batch_invariant: bool = False) -> np.ndarray:
        """Class probabilities (B, 3) float64 for raw (un-normalised) windows x (B, n_inputs),
        time-major over the model's features.

        `batch_invariant`: every row's result is bit-for-bit what it is alone (blocked path).
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_inputs:
            raise InputError(f"windows must have shape (B, {self.n_inputs}), got {x.shape}")
        runner = _Runner(self, x.shape[0], blocked=batch_invariant)
        return runner.run(x).copy()

    def predict(self, windows: np.ndarray, *, batch_invariant: bool = False) -> np.ndarray:
        """Raw labels (B,) int8 for windows (B, window, n_features)."""
        w = np.asarray(windows)
        probs = self.forward(w.reshape(w.shape[0], -1), batch_invariant=batch_invariant)
        return np.argmax(probs, axis=1).astype(np.int8)


class _Runner:
    """Preallocated forward pass for a fixed batch: the fast path, or fixed row blocks."""

    def __init__(self, model: MlpModel, batch: int, blocked: bool) -> None:
        self.tables: tuple[np.ndarray, ...] = model.tables
        self.inv_scale: np.ndarray | None = model.inv_scale
        self.batch = batch
        self.blocked = blocked
        rows = -(-batch // BLOCK_ROWS) * BLOCK_ROWS if blocked else batch
        self.rows = rows
        self.n_in = model.n_inputs
        # Each buffer carries a trailing column of ones: the bias row of the next table.
        self.x = np.ones((rows, self.n_in + 1))
        if rows > batch:
            self.x[batch:, : self.n_in] = 0.0  # padding rows: a fixed, finite input
        self.h = [np.ones((rows, t.shape[1] + 1)) for t in self.tables]
        self.out = [h[:, :-1] for h in self.h]
        self.probs: np.ndarray = self.out[-1][:batch]
        self.vec = batch == 1 and not blocked
        if self.vec:
            # B = 1 (the real-time loop): 1-D float32 buffers and weights (the gemv path, the
            # fewest numpy calls, half the memory traffic: the loop's worst cycles are cache
            # misses on these weights). Probabilities agree with float64 to about 1e-6.
            self.tables = tuple(_flush_subnormals(t.astype(np.float32)) for t in model.tables)
            if model.inv_scale is not None:
                self.inv_scale = model.inv_scale.astype(np.float32)
            self.x1 = np.ones(self.n_in + 1, dtype=np.float32)
            self.h1 = [np.ones(t.shape[1] + 1, dtype=np.float32) for t in self.tables]
            self.out1 = [h[:-1] for h in self.h1]
            self.probs = self.out1[-1][None, :]

    def run(self, x: np.ndarray) -> np.ndarray:
        """x: (batch, n_in) raw inputs -> probs (batch, 3) float64 (a view, reused)."""
        src: np.ndarray
        out: np.ndarray
        head: np.ndarray
        if self.vec:
            head = self.x1[: self.n_in]
            head[:] = x.reshape(-1)
            if self.inv_scale is not None:
                np.multiply(head, self.inv_scale, out=head)
                np.arcsinh(head, out=head)
            src = self.x1
            last = len(self.tables) - 1
            for i, table in enumerate(self.tables):
                out = self.out1[i]
                np.dot(src, table, out=out)
                if i < last:
                    np.maximum(out, _ZERO32, out=out)  # a float32 zero: no cast per call
                src = self.h1[i]
            _softmax_one(self.out1[-1])
            return self.probs
        head = self.x[: self.batch, : self.n_in]
        head[:] = x
        if self.inv_scale is not None:
            np.multiply(head, self.inv_scale, out=head)
            np.arcsinh(head, out=head)
        src = self.x
        last = len(self.tables) - 1
        for i, table in enumerate(self.tables):
            out = self.out[i]
            if self.blocked:
                for r in range(0, self.rows, BLOCK_ROWS):
                    np.matmul(src[r : r + BLOCK_ROWS], table, out=out[r : r + BLOCK_ROWS])
            else:
                np.matmul(src, table, out=out)
            if i < last:
                np.maximum(out, 0.0, out=out)
            src = self.h[i]
        _softmax_rows(self.out[-1])
        return self.probs


def _flush_subnormals(table: np.ndarray) -> np.ndarray:
    """Zero the weights too small for a normal float32 (in place; returns the table).

    L2 decay leaves the weights of dead units at 1e-38..1e-45, subnormal in float32; every
    multiply with one takes the CPU's slow path (a trained model ran 3x slower than a random
    one: p50 44 us against 14 us). Their contribution is below 1e-38 of an activation.
    """
    table[np.abs(table) < np.finfo(table.dtype).tiny] = 0.0
    return table


_ZERO32 = np.float32(0.0)


def _softmax_one(z: np.ndarray) -> None:
    """In-place softmax of the three outputs of the B = 1 path in Python floats: a fraction
    of the five numpy calls' cost (about 1 us against 3.4 us)."""
    a, b, c = z.tolist()
    top = max(a, b, c)
    ea, eb, ec = math.exp(a - top), math.exp(b - top), math.exp(c - top)
    total = ea + eb + ec
    z[:] = (ea / total, eb / total, ec / total)


def _softmax_rows(z: np.ndarray) -> None:
    """In-place softmax over each row (elementwise per row: batch-invariant)."""
    z -= z.max(axis=1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=1, keepdims=True)


# ---------------------------------------------------------------------------------- source


def _one(value: Any) -> float:
    """The one row's value: a scalar-mode loop passes floats, a batch of one arrays."""
    return value if isinstance(value, float) else float(value[0])


class MlpSource(SubtaskSource):
    """The MLP as the loop's subtask source: its own signal window, inference every cycle.

    Until a row's window is full (the first `window - 1` cycles of a trial, 118 ms at 500 Hz)
    the row outputs a valid Idle: every trial starts Idle, and the processor starts from Idle,
    so this is what the processor would hold anyway; marking it invalid would put the loop in
    its fallback (Contact parameters, a safety flag) at every trial start. A non-finite sample
    makes the row invalid (raw -1, probabilities 0) until it has left the window.

    `batch_invariant=True` (simulated studies): matmuls in fixed blocks of BLOCK_ROWS rows, so a
    trial gives bit-for-bit the same labels alone or in any batch. False: the fastest path
    (B = 1 in the real-time loop: 1-D buffers, two numpy calls per layer).
    """

    name = "mlp"

    def __init__(self, model: MlpModel, batch: int, batch_invariant: bool = False) -> None:
        super().__init__(batch)
        self.model = model
        self.batch_invariant = bool(batch_invariant)
        self.window = SignalWindow(batch, model.window, model.features)
        self._features = model.features
        self._runner = _Runner(model, batch, blocked=self.batch_invariant)
        self._bad_left = np.zeros(batch, dtype=np.int64)  # cycles until a bad sample leaves
        self._single = batch == 1
        self._ran = False  # B = 1: the last update ran the model (what `warm` may repeat)
        self._n_in = model.n_inputs
        self._idle = np.zeros(N_CLASSES, dtype=np.float32)
        self._idle[IDLE] = 1.0

    def update(self, obs: Observation) -> None:
        self.window.push(obs)
        if self._single:
            self._update_one(obs)
            return
        fresh_bad = np.zeros(self.raw.size, dtype=bool)
        for name in self._features:
            fresh_bad |= ~np.isfinite(getattr(obs, name))
        bad_left = self._bad_left
        if fresh_bad.any():
            bad_left[fresh_bad] = self.window.length
        self._update_batch(bad_left > 0)
        np.subtract(bad_left, 1, out=bad_left, where=bad_left > 0)

    def _update_one(self, obs: Observation) -> None:
        # Scalars through math: a handful of numpy calls less on the real-time path.
        for name in self._features:
            if not math.isfinite(_one(getattr(obs, name))):
                self._bad_left[0] = self.window.length
        self._ran = False
        left = int(self._bad_left[0])
        if left > 0:
            self._bad_left[0] = left - 1
            self.valid[0] = False
            self.raw[0] = -1
            self.probs[0] = 0.0
            return
        self.valid[0] = True
        if self.window.count[0] < self.window.length:
            self.probs[0] = self._idle
            self.raw[0] = IDLE
            return
        probs = self._runner.run(self.window.view().reshape(1, self._n_in))
        self._ran = True
        self.probs[0] = probs[0]
        self.raw[0] = probs[0].argmax()

    def warm(self) -> None:
        """The forward pass on the current window into the runner's scratch buffers: the
        weights and the code path come back into cache; probs, raw and valid are untouched.
        Only on a window the last update ran the model on (full, never a non-finite sample)."""
        if self._ran:
            self._runner.run(self.window.view().reshape(1, self._n_in))

    def _update_batch(self, bad: np.ndarray) -> None:
        x = self.window.view().reshape(self.raw.size, self._n_in)
        if bad.any():
            x = np.where(bad[:, None], 0.0, x)  # keep NaN out of the (shared) matmul blocks
        probs = self._runner.run(x)
        self.probs[:] = probs
        self.raw[:] = np.argmax(probs, axis=1)
        filling = ~self.window.full
        if filling.any():
            self.probs[filling] = self._idle
            self.raw[filling] = IDLE
        self.valid[:] = ~bad
        if bad.any():
            self.probs[bad] = 0.0
            self.raw[bad] = -1

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:
        self.window.reset(rows)
        self._bad_left[rows] = 0
        self._ran = False
        self.probs[rows] = self._idle
        self.raw[rows] = IDLE
        self.valid[rows] = True

    def describe(self) -> dict[str, object]:
        return {"source": self.name, **self.model.describe()}
