"""Benchmarks, in one place: the modules behind `phrilab bench NAME` (each has configure(parser)
and run(args)) and the stand-alone measurement scripts (`python benchmarks/NAME.py --help`)."""

from __future__ import annotations

import signal
import subprocess
from typing import Any


def stop_process(
    proc: subprocess.Popen[Any], sig: int | None = signal.SIGTERM, timeout_s: float = 10.0
) -> int:
    """Stop a process a benchmark (or a test) started: `sig` if it still runs (None: it was
    told another way, only wait), wait up to timeout_s, then kill it. Its exit code."""
    if sig is not None and proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
