"""A tiny simulated study (2 participants x 2 conditions x 1 repetition, the fast profile),
simulated once per test run and shared by tests/test_import.py and tests/test_export.py."""

from __future__ import annotations

import shutil
from pathlib import Path

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

_CACHE: dict[str, Path] = {}


def tiny_study(root: Path) -> Path:
    """Folder of the tiny study (written under `root` the first time, reused after)."""
    if "tiny" not in _CACHE:
        from analysis.study import preset, simulate_study, write_study

        spec = preset(
            "paper-testing", participants=2, reps=1, conditions=("C1", "C2"), profile="fast"
        )
        _CACHE["tiny"] = write_study(simulate_study(spec, jobs=1), root / "tiny-study")
    return _CACHE["tiny"]


def copy_study(study: Path, dest: Path) -> Path:
    """A private copy of a study folder (for tests that damage it)."""
    return Path(shutil.copytree(study, dest))


def row_counts(engine: Engine) -> dict[str, int]:
    """Rows in every table of the trial database."""
    from server.models import Base

    with Session(engine) as db:
        return {
            name: int(db.scalar(select(func.count()).select_from(table)) or 0)
            for name, table in Base.metadata.tables.items()
        }
