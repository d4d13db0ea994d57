"""`phrilab gen-ui`: write the browser's constants (ui/generated/wire.js) from the Python
definitions (server.ui_constants); `--check` only says whether the file is stale.

    phrilab gen-ui
    phrilab gen-ui --check     # exit 1 when ui/generated/wire.js is stale
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--check", action="store_true", help="exit 1 if the file is stale")
    parser.add_argument("--out", type=Path, help="where to write (default ui/generated/wire.js)")


def run(args: argparse.Namespace) -> int:
    from server.ui_constants import OUTPUT, stale, write

    out = args.out or OUTPUT
    if args.check:
        if stale(out):
            print(f"phrilab gen-ui: {out} is stale: run phrilab gen-ui", file=sys.stderr)
            return 1
        print(f"phrilab gen-ui: {out} is up to date")
        return 0
    print(f"phrilab gen-ui: {out} {'written' if write(out) else 'already up to date'}")
    return 0
