"""`phrilab bench NAME`: speed measurements, one module per benchmark in `benchmarks`.

    phrilab bench step --json
    phrilab bench loop --rate 1000 --seconds 60 --json

Benchmarks print figures; they never assert. `phrilab bench all` runs each with its defaults.
"""

from __future__ import annotations

import argparse
import importlib
from types import ModuleType

# name -> one-line help; the module is benchmarks.<name>.
BENCHES: dict[str, str] = {
    "step": "time per controller step (IOAC, FOAC, the whole chain)",
    "loop": "the real-time loop against the sim plant while another process reads the stream",
    "stream": "shared-memory stream latency, writer -> reader in another process",
    "sim": "real-time factor of a batched simulated study",
    "sweep": "sweep cells per minute, local pool against a local Ray, and Ray's overhead per task",
    "infer": "classifier inference per window: numpy path against torch eager",
    "prompt": "prompt latency, controller phase event -> page update in a real browser",
    "export": "export time of a simulated 144-trial study",
    "liveview": "loop statistics with and without live-view clients",
    "lsl": "loop statistics with and without the LSL outlets and their inlets",
}


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, help_ in BENCHES.items():
        p = sub.add_parser(name, help=help_, description=help_)
        try:
            _module(name).configure(p)
        except ModuleNotFoundError as exc:
            if exc.name != f"benchmarks.{name}":
                raise
    sub.add_parser("all", help="run every benchmark with its defaults")


def _module(name: str) -> ModuleType:
    # Bench modules import their heavy dependencies inside run(), so importing all is cheap.
    return importlib.import_module(f"benchmarks.{name}")


def run(args: argparse.Namespace) -> int:
    if args.bench == "all":
        code = 0
        for name in BENCHES:
            print(f"== bench {name}")
            mod = _module(name)
            p = argparse.ArgumentParser()
            mod.configure(p)
            code |= int(mod.run(p.parse_args([])) or 0)
        return code
    return int(_module(args.bench).run(args) or 0)
