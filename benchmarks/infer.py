"""`phrilab bench infer`: classifier inference per window, the controller's numpy path against
torch eager, interleaved in one run (B = 1, as in the real-time loop).

    phrilab bench infer --json
    phrilab bench infer --model model.phm --windows 50000

numpy: `MlpSource`'s B = 1 forward pass on the window view (normalise, 6 layers, softmax).
source: the whole `MlpSource.update` of one cycle (window push, checks, forward, outputs).
torch: the same model as a torch module (`analysis.training.torch_reference`), torch.no_grad,
one thread, on a (1, 180) tensor of the same window. Without --model: random weights of the
paper's shape (180 -> 5 x 75 -> 3). The paper: 2.8 ms per window (C++ TensorFlow, Xeon W-2123).
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", metavar="MODEL.phm", help="a trained model (default: random)")
    parser.add_argument("--windows", type=int, default=20000, help="timed windows per path")
    parser.add_argument("--seed", type=int, default=1, help="random weights and signals")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def random_model(seed: int = 1) -> Any:
    """A model of the paper's shape with Glorot-uniform weights and plausible statistics."""
    import numpy as np

    from controller.mlp import encode_model, model_from_bytes

    rng = np.random.default_rng(seed)
    shapes = [(180, 75)] + [(75, 75)] * 4 + [(75, 3)]
    kernels = [
        rng.uniform(-1, 1, s).astype(np.float32) * np.float32(np.sqrt(6 / sum(s))) for s in shapes
    ]
    biases = [rng.normal(0, 0.05, s[1]).astype(np.float32) for s in shapes]
    data = encode_model(
        kernels,
        biases,
        mean=np.array([0.02, 10.0, 12.0]),
        std=np.array([0.03, 12.0, 12.0]),
        window=60,
        rate_hz=500.0,
        info={"note": "random weights (bench)"},
    )
    return model_from_bytes(data, "random model")


def measure(model: Any, windows: int, seed: int = 1) -> dict[str, Any]:
    import time

    import numpy as np
    import torch

    from analysis.training import torch_reference
    from controller.mlp import MlpSource
    from controller.sources import Observation

    torch.set_num_threads(1)
    ref = torch_reference(model)
    src = MlpSource(model, 1)
    rng = np.random.default_rng(seed)
    scale = model.std

    def obs(k: int) -> Observation:
        z = rng.normal(size=3) * scale + model.mean
        one = np.zeros(1)
        return Observation(
            t_s=one + k / model.rate_hz,
            x_m=one.copy(),
            v_mps=z[:1],
            f_int_n=z[1:2],
            f_h_n=z[2:],
            truth=np.full(1, -1, dtype=np.int8),
        )

    for k in range(model.window):
        src.update(obs(k))
    runner = src._runner  # the exact path MlpSource takes for B = 1
    view = src.window.view().reshape(1, -1)
    xt = torch.from_numpy(view.astype(np.float32))
    clock = time.perf_counter_ns
    numpy_ns = np.empty(windows)
    torch_ns = np.empty(windows)
    source_ns = np.empty(windows)
    observations = [obs(k) for k in range(256)]
    with torch.no_grad():
        for _ in range(500):  # warm-up of both paths
            runner.run(view)
            ref(xt)
        for i in range(windows):
            o = observations[i & 255]
            t0 = clock()
            src.update(o)
            t1 = clock()
            runner.run(view)
            t2 = clock()
            ref(xt)
            t3 = clock()
            source_ns[i], numpy_ns[i], torch_ns[i] = t1 - t0, t2 - t1, t3 - t2

    def stats(ns: np.ndarray) -> dict[str, float]:
        us = ns / 1000.0
        return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99))}

    n, t = stats(numpy_ns), stats(torch_ns)
    return {
        "numpy_us": n,
        "torch_us": t,
        "speedup_p50": t["p50"] / n["p50"],
        "source_update_us": stats(source_ns),
        "windows": windows,
        "model": model.name,
    }


def run(args: argparse.Namespace) -> int:
    from controller.errors import InputError
    from controller.mlp import load_model

    if args.windows < 100:
        raise InputError("--windows must be at least 100")
    model = load_model(args.model) if args.model else random_model(args.seed)
    result = measure(model, args.windows, args.seed)
    if args.json:
        print(json.dumps(result))
        return 0
    n, t, s = result["numpy_us"], result["torch_us"], result["source_update_us"]
    print(f"model: {result['model']}, {result['windows']} windows, B = 1")
    print(f"numpy (controller path)  p50 {n['p50']:7.1f} us   p99 {n['p99']:7.1f} us")
    print(f"MlpSource.update (cycle) p50 {s['p50']:7.1f} us   p99 {s['p99']:7.1f} us")
    print(f"torch eager, 1 thread    p50 {t['p50']:7.1f} us   p99 {t['p99']:7.1f} us")
    print(f"speedup at p50: {result['speedup_p50']:.1f}x (paper: 2800 us per window)")
    return 0
