"""`phrilab` command line: one verb per module in `phrilab.commands`, imported only when used.

Importing a verb's module lazily keeps `phrilab controller` free of the server and of torch.

    phrilab --help
    phrilab response --m 50 --b 300 --alpha 0.85 --json
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from types import ModuleType

from controller import __version__
from controller.errors import PhrilabError

# verb -> one-line help; the module is phrilab.commands.<verb with '-' as '_'> (see _MODULES).
VERBS: dict[str, str] = {
    "serve": "start the experiment server, the controller process and the live view",
    "controller": "run the real-time controller process",
    "sim-robot": "run the simulated robot as a UDP peer process",
    "response": "force-step response of an admittance controller",
    "stability": "critical damping and stability map of the Contact phase",
    "metrics": "the paper's metrics for one trial",
    "simulate": "simulate a whole study (participants x conditions x repetitions)",
    "sweep": "a grid of simulated studies (cells x draws), resumable, local or on Ray",
    "analyze": "a study's statistics, figures and report (simulated, database or export)",
    "conditions": "list or validate admittance conditions",
    "train": "train the subtask classifier",
    "evaluate": "evaluate a classifier model on trials",
    "label": "suggest subtask onsets (auto labels) for trials",
    "db": "database maintenance (upgrade)",
    "export": "export the trial database (sqlite, csv or parquet)",
    "import": "import a simulated study into the trial database",
    "bench": "benchmarks (loop, stream, sim, infer, step, ...)",
    "gen-ui": "generate the browser's constants (ui/generated/wire.js) from the Python ones",
}


_MODULES = {"import": "import_"}  # verbs that are Python keywords


def _module(verb: str) -> ModuleType:
    name = _MODULES.get(verb, verb.replace("-", "_"))
    return importlib.import_module("phrilab.commands." + name)


PRIVATE_UMASK = 0o077
"""Every file phrilab creates is 0600 and every folder 0700 (participant data)."""


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="phrilab",
        description="phrilab: adaptive admittance control for collaborative-drilling studies",
    )
    parser.add_argument("--version", action="version", version=f"phrilab {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    chosen = next((a for a in args_in if not a.startswith("-")), None)
    for verb, help_ in VERBS.items():
        p = sub.add_parser(verb, help=help_, description=help_)
        if verb == chosen:
            _module(verb).configure(p)
    args = parser.parse_args(args_in)
    os.umask(PRIVATE_UMASK)  # the database, trial logs, keys and exports: the owner's only
    if args.verb is None:
        parser.print_help()
        return 2
    try:
        return int(_module(args.verb).run(args) or 0)
    except PhrilabError as exc:
        print(f"phrilab {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
