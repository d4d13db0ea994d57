"""The sweep's Ray engine: every cell is one Ray task (analysis.sweep.simulate_cell).

    phrilab sweep sweep.toml --engine ray --out sweeps/rpm                  # a local Ray
    phrilab sweep sweep.toml --engine ray --address HOST:6379 --out ...     # a cluster

Without an address (and no RAY_ADDRESS) Ray starts a local instance for this run and stops it
at the end; with one it joins that cluster, whose nodes must import the same phrilab
(docs/sweeps.md). If Ray is already initialised in this process (a test), it is used as is.
The only module that imports Ray.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from analysis.sweep import Cell, CellDone, simulate_cell
from controller.errors import InputError


def run_ray(cells: Sequence[Cell], on_cell: CellDone, address: str | None = None) -> None:
    """Submit every cell as a task (1 CPU each); on_cell(cell, summaries) as each finishes
    (in the order they finish)."""
    try:
        import ray
    except ImportError:
        raise InputError(
            "the ray engine needs Ray: pip install 'phrilab[sweep]' (or use --engine local)"
        ) from None
    started = not ray.is_initialized()
    if started:
        try:
            # Workers' output is not relayed: stdout stays the CLI's (--json).
            ray.init(
                address=address,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING,
            )
        except ConnectionError as exc:
            raise InputError(f"--address {address}: cannot reach a Ray cluster ({exc})") from None
    try:
        task = ray.remote(num_cpus=1)(simulate_cell)
        waiting: dict[Any, Cell] = {task.remote(c.spec, c.draws): c for c in cells}
        while waiting:
            ready, _ = ray.wait(list(waiting), num_returns=1)
            for ref in ready:
                on_cell(waiting.pop(ref), ray.get(ref))
    finally:
        if started:
            ray.shutdown()
