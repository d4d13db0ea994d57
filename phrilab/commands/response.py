"""`phrilab response`: velocity response of the admittance controller to a force step.

    phrilab response --m 50 --b 300 --alpha 0.85 --rate 500 --duration 2 --force 1 --json
    phrilab response --alpha 0.85 --plot response.png

The step follows the controller's convention: F_0 = 0, F_n = force for n >= 1, and the output
at sample n responds to F_n. alpha = 1 runs the IOAC, alpha < 1 the FOAC (Grünwald-Letnikov,
--memory seconds of history with tail correction). Without --json: a short table and the
steady state F/b.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from controller.admittance import DEFAULT_MEMORY_S, step_response
from controller.errors import InputError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--m", type=float, default=50.0, help="admittance mass m, kg s^(alpha-1) (50)"
    )
    parser.add_argument("--b", type=float, default=300.0, help="admittance damping b, N s/m (300)")
    parser.add_argument(
        "--alpha",
        type=float,
        default=0.85,
        help="fractional order alpha in (0, 1]; 1 is the IOAC (0.85)",
    )
    parser.add_argument("--rate", type=float, default=500.0, help="loop rate, 500 or 1000 Hz")
    parser.add_argument("--duration", type=float, default=2.0, help="simulated time, s (2)")
    parser.add_argument("--force", type=float, default=1.0, help="force step F, N (1)")
    parser.add_argument(
        "--memory",
        type=float,
        default=DEFAULT_MEMORY_S,
        help=f"FOAC memory, s ({DEFAULT_MEMORY_S:g})",
    )
    parser.add_argument("--rows", type=int, default=10, help="rows of the printed table (10)")
    parser.add_argument("--json", action="store_true", help='print {"t": [...], "v": [...]}')
    parser.add_argument("--plot", metavar="FILE.png", help="draw v(t) to FILE.png")


def _plot(t: np.ndarray, v: np.ndarray, args: argparse.Namespace, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    kind = "IOAC" if args.alpha == 1.0 else f"FOAC, alpha = {args.alpha:g}"
    ax.plot(t, v * 1e3, label=f"{kind}, m = {args.m:g}, b = {args.b:g}")
    ax.axhline(args.force / args.b * 1e3, color="0.5", ls="--", lw=0.8, label="F/b")
    ax.set_xlabel("t, s")
    ax.set_ylabel("v_ref, mm/s")
    ax.set_title(f"Response to a {args.force:g} N step at {args.rate:g} Hz")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=120)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def run(args: argparse.Namespace) -> int:
    if args.rows < 1:
        raise InputError(f"--rows must be >= 1 (got {args.rows})")
    t, v = step_response(
        args.m,
        args.b,
        args.alpha,
        args.rate,
        args.duration,
        force_n=args.force,
        memory_s=args.memory,
    )
    if args.plot:
        _plot(t, v, args, args.plot)
    if args.json:
        print(json.dumps({"t": t.tolist(), "v": v.tolist()}))
        return 0
    kind = "IOAC" if args.alpha == 1.0 else f"FOAC (alpha {args.alpha:g}, memory {args.memory:g} s)"
    print(
        f"{kind}, m = {args.m:g}, b = {args.b:g} N s/m, {args.force:g} N step at {args.rate:g} Hz"
    )
    steady = args.force / args.b
    print(f"{'t, s':>8}  {'v, m/s':>12}  {'v b/F':>7}")
    for i in np.unique(np.linspace(0, len(t) - 1, args.rows + 1).round().astype(int))[1:]:
        print(f"{t[i]:8.3f}  {v[i]:12.6g}  {v[i] / steady:7.4f}")
    print(f"final v = {v[-1]:.6g} m/s; steady state F/b = {steady:.6g} m/s")
    if args.plot:
        print(f"plot written to {args.plot}")
    return 0
