"""Training the subtask classifier with torch, as the paper did with Keras (Sec. 2.5).

    phrilab train --data studies/training --out model.phm --seed 1

    from analysis.training import TrainConfig, train, save_model
    trained = train("studies/training", TrainConfig(seed=1), progress=print)
    save_model(trained, "model.phm")      # or trained.to_bytes() for the model registry

The paper's network and training: 180 inputs -> 5 x (Dense 75, ReLU, Dropout 0.1) -> Dense 3,
softmax; cross-entropy; L2 0.001 on every kernel; Adam, learning rate 0.001; Glorot-uniform
kernels, zero biases; batch 128; at most 80 epochs; the epoch with the best validation
accuracy is kept. Every number is a `TrainConfig` field (and a `phrilab train` flag).

L2 as Keras applies it: `kernel_regularizer=l2(0.001)` adds 0.001 * sum(W^2) of each kernel to
the loss (biases free). Its gradient is 0.002 W, so it equals torch's *coupled* Adam
`weight_decay=0.002` on the kernels only (added to the gradient before the moment estimates),
not AdamW's decoupled decay, and not `weight_decay=0.001`. It is written out in the loss here.
Adam's epsilon is Keras's default, 1e-7 (torch's is 1e-8).

Deterministic for a seed: torch.manual_seed (initialisation, dropout), a seeded numpy shuffle,
torch.use_deterministic_algorithms and a fixed number of threads (default 1; another thread
count is another, equally deterministic, result).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from analysis.datasets import Dataset, DatasetConfig, LabelledTrial, build_dataset, load_trials
from controller import __version__
from controller.errors import InputError
from controller.mlp import MlpModel, encode_model, model_from_bytes, write_model
from controller.subtask import CONTACT, N_CLASSES

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class AugmentConfig:
    """Per-window random changes of the training windows (off by default: the paper has none).

    v_gain, f_gain: log-uniform gain ranges on the velocity and on both forces (one factor for
    F_int and F_h, so their difference keeps its meaning): other admittances (v/F) and other
    force levels than the training study's. flip: probability of negating all three features
    of an Idle or Driving window (driving backwards is still Driving; Contact is not flipped).
    f_offset_n: standard deviation of a constant added to each force sensor's window (another
    session's tare residue), N.
    """

    v_gain: tuple[float, float] = (1.0, 1.0)
    f_gain: tuple[float, float] = (1.0, 1.0)
    flip: float = 0.0
    f_offset_n: float = 0.0  # sd of an added constant per force sensor and window (tare bias)

    def __post_init__(self) -> None:
        for name in ("v_gain", "f_gain"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
                raise InputError(f"augmentation {name} must be 0 < low <= high, got {lo}, {hi}")
        if not 0.0 <= self.flip <= 1.0:
            raise InputError(f"augmentation flip must be a probability, got {self.flip}")
        if not (np.isfinite(self.f_offset_n) and self.f_offset_n >= 0):
            raise InputError(f"augmentation force offset must be >= 0, got {self.f_offset_n}")

    @property
    def active(self) -> bool:
        return (
            self.v_gain != (1.0, 1.0)
            or self.f_gain != (1.0, 1.0)
            or self.flip > 0
            or self.f_offset_n > 0
        )

    def offsets(self, rng: np.random.Generator, k: int) -> np.ndarray | None:
        """(k, 3) additive offsets (0 for v; F_int and F_h drawn apart), or None if off."""
        if self.f_offset_n <= 0:
            return None
        out = np.zeros((k, 3))
        out[:, 1:] = rng.normal(0.0, self.f_offset_n, (k, 2))
        return out

    def gains(self, rng: np.random.Generator, labels: np.ndarray) -> np.ndarray:
        """(k, 3) gains for windows with these labels (FEATURES order: v, F_int, F_h)."""
        k = labels.size
        lv, hv = np.log(self.v_gain)
        lf, hf = np.log(self.f_gain)
        g = np.empty((k, 3))
        g[:, 0] = np.exp(rng.uniform(lv, hv, k))
        g[:, 1] = np.exp(rng.uniform(lf, hf, k))
        g[:, 2] = g[:, 1]
        flip = (rng.random(k) < self.flip) & (labels != CONTACT)
        g[flip] *= -1.0
        return g


DEFAULT_DATASET = DatasetConfig(stride=5, transform="asinh")
"""Training windows every 5 samples (10 ms at 500 Hz: minutes instead of most of an hour on two
cores) of asinh-transformed features (docs/classifier.md: why)."""
DEFAULT_AUGMENT = AugmentConfig(v_gain=(1.0, 4.0), flip=0.5)
"""Velocity gains up to 4 (the testing study's admittance is 2-10x the training study's) and
Driving in both directions (docs/classifier.md)."""


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters: the network and optimiser are the paper's. Departures, all documented in
    docs/classifier.md and undone by `paper_config()`: windows every 5 samples, the asinh
    feature transform, augmentation, and early stopping after 10 epochs without progress."""

    epochs: int = 80  # at most
    batch_size: int = 128
    lr: float = 1e-3
    l2: float = 1e-3  # Keras kernel regulariser: loss += l2 * sum(W^2) per kernel
    dropout: float = 0.1
    hidden: int = 75  # units per hidden layer
    layers: int = 5  # hidden layers
    patience: int = 10  # stop after this many epochs without a better validation accuracy; 0: never
    seed: int = 1  # initialisation, dropout, shuffling
    threads: int = 1  # torch intra-op threads (results are deterministic per thread count)
    adam_eps: float = 1e-7  # Keras's default
    dataset: DatasetConfig = DEFAULT_DATASET
    augment: AugmentConfig = DEFAULT_AUGMENT

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.hidden < 1 or self.layers < 0:
            raise InputError("epochs, batch size and hidden units must be >= 1, layers >= 0")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise InputError(f"learning rate must be > 0, got {self.lr}")
        if not (np.isfinite(self.l2) and self.l2 >= 0):
            raise InputError(f"L2 must be >= 0, got {self.l2}")
        if not 0.0 <= self.dropout < 1.0:
            raise InputError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.patience < 0 or self.threads < 1:
            raise InputError("patience must be >= 0 and threads >= 1")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Progress:
    """One progress report: after every batch (val_accuracy None) and at each epoch's end."""

    epoch: int  # 1-based
    epochs: int
    batch: int  # batches done in this epoch
    batches: int
    loss: float  # running mean over this epoch's batches (with dropout, L2 included)
    accuracy: float  # running training accuracy
    val_accuracy: float | None = None
    best_epoch: int = 0


ProgressFn = Callable[[Progress], None]


@dataclass
class TrainedModel:
    """The kept epoch's weights and everything the model file's header says about them."""

    kernels: list[np.ndarray]  # (in, out) float32, Keras layout
    biases: list[np.ndarray]
    mean: np.ndarray
    std: np.ndarray
    window: int
    rate_hz: float
    config: TrainConfig
    dataset_config: DatasetConfig  # what the dataset was built with (window, transform, ...)
    fingerprint: str
    dataset_info: dict[str, Any]
    history: list[dict[str, float]]
    best_epoch: int
    validation: dict[str, Any]  # accuracy, f1_weighted, confusion of the kept epoch
    train_s: float

    def header_info(self) -> dict[str, Any]:
        return {
            "training": {
                "fingerprint": self.fingerprint,
                "config": {**self.config.to_dict(), "dataset": asdict(self.dataset_config)},
                "dataset": self.dataset_info,
                "best_epoch": self.best_epoch,
                "epochs_run": len(self.history),
                "history": self.history,
                "train_s": round(self.train_s, 3),
                "software_version": __version__,
            },
            "validation": self.validation,
        }

    def to_bytes(self) -> bytes:
        """The model file's bytes (for a file or the model registry)."""
        return encode_model(
            self.kernels,
            self.biases,
            mean=self.mean,
            std=self.std,
            window=self.window,
            rate_hz=self.rate_hz,
            transform=self.dataset_config.transform,
            scale=self.dataset_config.scale_array,
            info=self.header_info(),
            features=self.dataset_config.features,
        )

    def to_model(self) -> MlpModel:
        return model_from_bytes(self.to_bytes(), "trained model")


def save_model(trained: TrainedModel, path: str | Path) -> Path:
    """Write the model file atomically; never overwrites an existing file."""
    return write_model(path, trained.to_bytes())


# ---------------------------------------------------------------------------------- torch


def build_network(n_in: int, hidden: int, layers: int, dropout: float) -> torch.nn.Sequential:
    """Dense-ReLU-Dropout x layers, then Dense to 3 logits; Glorot-uniform, zero biases."""
    import torch

    mods: list[torch.nn.Module] = []
    width = n_in
    for _ in range(layers):
        mods += [torch.nn.Linear(width, hidden), torch.nn.ReLU(), torch.nn.Dropout(dropout)]
        width = hidden
    mods.append(torch.nn.Linear(width, N_CLASSES))
    net = torch.nn.Sequential(*mods)
    for m in net:
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.xavier_uniform_(m.weight)
            torch.nn.init.zeros_(m.bias)
    return net


def _linears(net: torch.nn.Module) -> list[torch.nn.Linear]:
    import torch

    return [m for m in net.modules() if isinstance(m, torch.nn.Linear)]


def torch_reference(model: MlpModel) -> torch.nn.Module:
    """The model as a torch module on raw windows (B, n_inputs) -> probabilities (B, 3), float32:
    g(x) (identity, or asinh(x / scale)), (g - mean) / std, the layers, softmax. The
    independent twin of `MlpModel.forward` (which folds the standardisation into layer 1)."""
    import torch

    class Reference(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.mean: torch.Tensor
            self.std: torch.Tensor
            self.register_buffer("mean", torch.tensor(np.tile(model.mean, model.window)).float())
            self.register_buffer("std", torch.tensor(np.tile(model.std, model.window)).float())
            scale = model.scale if model.scale is not None else np.ones(model.mean.size)
            self.scale: torch.Tensor
            self.register_buffer("scale", torch.tensor(np.tile(scale, model.window)).float())
            self.asinh = model.transform == "asinh"
            layers: list[torch.nn.Module] = []
            for i, (w, b) in enumerate(zip(model.kernels, model.biases, strict=True)):
                lin = torch.nn.Linear(w.shape[0], w.shape[1])
                with torch.no_grad():
                    lin.weight.copy_(torch.from_numpy(w.T.copy()))
                    lin.bias.copy_(torch.from_numpy(b.copy()))
                layers.append(lin)
                if i < len(model.kernels) - 1:
                    layers.append(torch.nn.ReLU())
            self.net = torch.nn.Sequential(*layers)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            g = torch.asinh(x / self.scale) if self.asinh else x
            return torch.softmax(self.net((g - self.mean) / self.std), dim=1)

    return Reference().eval()


class _TorchState:
    """Deterministic algorithms and a thread count for the duration of a training run."""

    def __init__(self, threads: int) -> None:
        import torch

        self.torch = torch
        self.threads = threads

    def __enter__(self) -> _TorchState:
        t = self.torch
        self._old = (t.get_num_threads(), t.are_deterministic_algorithms_enabled())
        t.set_num_threads(self.threads)
        t.use_deterministic_algorithms(True)
        return self

    def __exit__(self, *exc: object) -> None:
        threads, det = self._old
        self.torch.set_num_threads(threads)
        self.torch.use_deterministic_algorithms(det)


def regularised_loss(
    logits: torch.Tensor, labels: torch.Tensor, kernels: list[torch.Tensor], l2: float
) -> torch.Tensor:
    """Mean cross-entropy plus the Keras kernel regulariser l2 * sum(W^2) of every kernel."""
    import torch

    loss = torch.nn.functional.cross_entropy(logits, labels)
    if l2 > 0:
        loss = loss + l2 * sum((w * w).sum() for w in kernels)
    return loss


def _predict(net: torch.nn.Module, windows: Any, chunk: int = 16384) -> np.ndarray:
    """Argmax labels of every window of a WindowSet, in eval mode."""
    import torch

    out = np.empty(len(windows), dtype=np.int64)
    net.eval()
    with torch.no_grad():
        for a in range(0, len(windows), chunk):
            idx = np.arange(a, min(a + chunk, len(windows)))
            x, _ = windows.batch(idx)
            out[idx] = net(torch.from_numpy(x)).argmax(dim=1).numpy()
    return out


def fit(data: Dataset, config: TrainConfig, progress: ProgressFn | None = None) -> TrainedModel:
    """Train on a built dataset (see `train` for loading one)."""
    import torch

    from analysis.evaluation import classification_metrics

    t0 = time.perf_counter()
    with _TorchState(config.threads):
        torch.manual_seed(config.seed)
        rng = np.random.default_rng(config.seed)
        aug = config.augment
        cols = data.config.columns  # the augmentation draws all three features' factors
        n_in = data.config.window * data.mean.size
        net = build_network(n_in, config.hidden, config.layers, config.dropout)
        kernels = [m.weight for m in _linears(net)]
        opt = torch.optim.Adam(net.parameters(), lr=config.lr, eps=config.adam_eps)
        n = len(data.train)
        batches = -(-n // config.batch_size)
        best_acc, best_epoch, best_state = -1.0, 0, None
        history: list[dict[str, float]] = []
        for epoch in range(1, config.epochs + 1):
            net.train()
            order = rng.permutation(n)
            loss_sum = 0.0
            correct = 0
            seen = 0
            for b in range(batches):
                idx = order[b * config.batch_size : (b + 1) * config.batch_size]
                gains = aug.gains(rng, data.train.labels[idx]) if aug.active else None
                offsets = aug.offsets(rng, len(idx))
                xb, yb = data.train.batch(
                    idx,
                    None if gains is None else gains[:, cols],
                    None if offsets is None else offsets[:, cols],
                )
                x = torch.from_numpy(xb)
                y = torch.from_numpy(yb)
                logits = net(x)
                loss = regularised_loss(logits, y, kernels, config.l2)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                loss_sum += float(loss.detach()) * len(idx)
                correct += int((logits.argmax(dim=1) == y).sum())
                seen += len(idx)
                if progress is not None and (b % 50 == 0 or b == batches - 1):
                    progress(
                        Progress(
                            epoch,
                            config.epochs,
                            b + 1,
                            batches,
                            loss_sum / seen,
                            correct / seen,
                            None,
                            best_epoch,
                        )
                    )
            pred = _predict(net, data.validation)
            val_acc = float((pred == data.validation.labels).mean())
            history.append(
                {
                    "epoch": epoch,
                    "loss": loss_sum / seen,
                    "accuracy": correct / seen,
                    "val_accuracy": val_acc,
                }
            )
            if val_acc > best_acc:
                best_acc, best_epoch = val_acc, epoch
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            if progress is not None:
                progress(
                    Progress(
                        epoch,
                        config.epochs,
                        batches,
                        batches,
                        loss_sum / seen,
                        correct / seen,
                        val_acc,
                        best_epoch,
                    )
                )
            if config.patience and epoch - best_epoch >= config.patience:
                break
        assert best_state is not None
        net.load_state_dict(best_state)
        pred = _predict(net, data.validation)
        lins = _linears(net)
        ks = [m.weight.detach().numpy().T.astype(np.float32).copy() for m in lins]
        bs = [m.bias.detach().numpy().astype(np.float32).copy() for m in lins]
    metrics = classification_metrics(data.validation.labels, pred)
    return TrainedModel(
        kernels=ks,
        biases=bs,
        mean=data.mean.copy(),
        std=data.std.copy(),
        window=data.config.window,
        rate_hz=data.rate_hz,
        config=config,
        dataset_config=data.config,
        fingerprint=data.fingerprint,
        dataset_info={
            **data.info,
            "window": data.config.window,
            "stride": data.config.stride,
            "split_by": data.config.split_by,
            "split_seed": data.config.seed,
            "whole_trial": data.config.whole_trial,
            "validation_keys": sorted(data.validation.keys),
            "train_keys": sorted(data.train.keys),
        },
        history=history,
        best_epoch=best_epoch,
        validation=metrics.to_dict(),
        train_s=time.perf_counter() - t0,
    )


def paper_config(seed: int = 1) -> TrainConfig:
    """Exactly the paper's training: every window, standardised features, no augmentation,
    all 80 epochs (the best kept)."""
    return TrainConfig(
        seed=seed, patience=0, dataset=DatasetConfig(stride=1), augment=AugmentConfig()
    )


def train(
    data: str | Path | list[LabelledTrial],
    config: TrainConfig | None = None,
    progress: ProgressFn | None = None,
) -> TrainedModel:
    """Load (a study folder, a database URL, or trials), build the dataset, train."""
    config = config or TrainConfig()
    trials = (
        data
        if isinstance(data, list)
        else load_trials(data, whole_trial=config.dataset.whole_trial)
    )
    dataset = build_dataset(trials, config.dataset)
    return fit(dataset, config, progress)
