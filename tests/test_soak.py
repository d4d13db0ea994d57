"""A reduced soak (issue 15): a tiny simulated study through the real server and controller
at the fastest time scale: every trial completes, every sample of the controller's trial
logs is stored, `PRAGMA integrity_check` is ok. The full 12 x 3 x 4 study is
benchmarks/soak.py (its figures: docs/reliability.md)."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.soak import soak

pytestmark = pytest.mark.slow


@pytest.mark.timeout(300)
def test_a_reduced_soak_loses_nothing(tmp_path: Path) -> None:
    result = soak(tmp_path / "data", participants=2, conditions=("C1", "C2"), repetitions=1)
    assert result["trials"] == 4 and result["statuses"] == {"completed": 4}, result
    assert result["integrity_check"] == "ok", result
    assert not result["trials_with_samples_unaccounted"], result
    assert result["samples_stored"] >= result["samples_logged"] > 0, result
