"""What the controller asks the OS for (controller/realtime.py): each request is granted or
refused with a reason, and released again. The PM QoS request is read back from the kernel."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller import realtime
from controller.realtime import CPU_LATENCY_QOS


def _kernel_cpu_latency_us() -> int:
    """The kernel's current CPU latency target (the least of all open requests)."""
    fd = os.open(CPU_LATENCY_QOS, os.O_RDONLY)
    try:
        return int(struct.unpack("i", os.read(fd, 4))[0])
    finally:
        os.close(fd)


def test_cpu_latency_request_refused_with_a_reason(tmp_path: Path) -> None:
    assert realtime._hold_cpu_latency(0, str(tmp_path / "missing")).startswith("refused: ")
    assert realtime._hold_cpu_latency(0, str(tmp_path)).startswith("refused: ")  # a directory
    assert realtime._QOS_FD == []  # nothing held after a refusal


@pytest.mark.skipif(not os.access(CPU_LATENCY_QOS, os.W_OK), reason="needs write access")
def test_cpu_latency_held_until_released() -> None:
    before = _kernel_cpu_latency_us()  # 2e9 (no request), or another process's request
    try:
        assert realtime._hold_cpu_latency(0) == "0 us"
        assert _kernel_cpu_latency_us() == 0
        assert realtime._hold_cpu_latency(0) == "0 us" and len(realtime._QOS_FD) == 1  # once
    finally:
        realtime.release_realtime()
    assert realtime._QOS_FD == []
    assert _kernel_cpu_latency_us() == before  # ours is gone (0 only if someone else holds 0)


def test_cpu_resume_latency_of_one_cpu_set_and_restored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The loop's CPU alone polls ("n/a" in its sysfs file); release restores the old value,
    and a value left at "n/a" by a killed controller is restored to "0" (no limit)."""
    files = tmp_path / "cpu{}"
    monkeypatch.setattr(realtime, "CPU_RESUME_LATENCY", str(files))
    (tmp_path / "cpu1").write_text("0\n")
    try:
        assert realtime._hold_cpu_latency(0, cpu=1) == "0 us on cpu 1"
        assert (tmp_path / "cpu1").read_text() == "n/a"
    finally:
        realtime.release_realtime()
    assert (tmp_path / "cpu1").read_text() == "0"
    (tmp_path / "cpu1").write_text("n/a\n")  # left over
    realtime._hold_cpu_latency(0, cpu=1)
    realtime.release_realtime()
    assert (tmp_path / "cpu1").read_text() == "0"
    # No such file (no cpuidle): the machine-wide request instead, or a refusal
    got = realtime._hold_cpu_latency(0, cpu=7)
    realtime.release_realtime()
    assert got == "0 us" or got.startswith("refused: ")


@pytest.mark.skipif(
    not os.access(realtime.CPU_RESUME_LATENCY.format(0), os.W_OK), reason="needs write access"
)
def test_real_cpu_resume_latency_read_back() -> None:
    path = Path(realtime.CPU_RESUME_LATENCY.format(0))
    before = path.read_text().strip()
    try:
        realtime._hold_cpu_latency(0, cpu=0)
        assert path.read_text().strip() == "n/a"
    finally:
        realtime.release_realtime()
    assert path.read_text().strip() == (before if before != "n/a" else "0")


# --- benchmarks/host_jitter.py: what the machine takes from the loop's CPU -------------------


def _bench_script(name: str) -> Any:
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_host_jitter_finds_the_period_of_periodic_gaps() -> None:
    hj = _bench_script("host_jitter")
    rng = np.random.default_rng(3)
    period_ns = 2_500_000  # 400 Hz, as on this VM's host
    periodic = np.arange(400) * period_ns + 123_456 + rng.normal(0, 30_000, 400).astype(np.int64)
    noise = rng.integers(0, 400 * period_ns, 150)
    times = np.sort(np.concatenate([periodic, noise]))
    period, conc = hj.dominant_period_ms(times)
    assert period == pytest.approx(2.5)  # the shortest of 2.5, 5, 7.5, 10 ... that align
    assert conc > 0.6
    assert hj.phase_concentration(periodic, 2.5e6) > 0.9
    assert hj.phase_concentration(noise, 2.5e6) < 0.2  # no period: phases spread out
    assert hj.phase_concentration(np.zeros(0, dtype=np.int64), 2.5e6) == 0.0


def test_host_jitter_summary_counts_what_it_was_given() -> None:
    hj = _bench_script("host_jitter")
    gaps = np.array([[0, 20_000], [2_500_000, 100_000], [5_000_000, 100_000], [7_000_000, 30_000]])
    out = hj.summarize(gaps, 2.0, 40_000)
    assert out["gaps"] == 4 and out["gaps_per_s"] == 2.0 and out["long_gaps"] == 2
    assert out["stolen_fraction"] == pytest.approx(250_000 / 1e9 / 2.0)
    assert out["gap_us"]["max"] == 100.0 and out["gap_us"]["p50"] == pytest.approx(65.0)
    empty = hj.summarize(np.zeros((0, 2), dtype=np.int64), 1.0, 40_000)
    assert empty["gaps"] == 0 and math.isnan(empty["gap_us"]["p99"])


def test_host_jitter_runs_on_this_machine() -> None:
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "host_jitter.py"
    out = subprocess.run(
        [sys.executable, str(script), "--seconds", "0.3", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    data = json.loads(out.stdout)
    assert 0.3 <= data["seconds"] < 0.6  # spun to the end (plus the last gap)
    assert data["cpu"] in os.sched_getaffinity(0) and data["gaps"] >= 0
    assert 0.0 <= data["stolen_fraction"] < 1.0
    bad = subprocess.run(
        [sys.executable, str(script), "--seconds", "-1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "seconds must be" in bad.stderr


def test_cycle_pattern_finds_the_position_a_rhythm_hits(tmp_path: Path) -> None:
    """Synthetic cycles at 500 Hz: the first 10 s have every 5th cycle (position 3) slow, as a
    400 Hz rhythm phase-locked onto the compute window does; the next 10 s are slow at random."""
    cp = _bench_script("cycle_pattern")
    rng = np.random.default_rng(2)
    n = 10_000
    seq = np.arange(100, 100 + n)
    t = seq / 500.0
    compute = rng.normal(75, 5, n)
    first = t - t[0] < 10
    compute[first & (seq % 5 == 3)] += 120
    random_slow = ~first & (rng.random(n) < 0.03)
    compute[random_slow] += 120
    rows = cp.pattern(compute, seq, t, period=5, threshold_us=150, window_s=10)
    assert [r["t_s"] for r in rows] == [0.0, 10.0] and sum(r["cycles"] for r in rows) == n
    locked, spread = rows
    assert locked["locked"] and locked["slow_by_position"] == [0, 0, 0, 1000, 0]
    assert not spread["locked"] and spread["slow"] == int(random_slow.sum())
    assert min(spread["slow_by_position"]) > 0.1 * spread["slow"]
    assert locked["p99_us"] > 190 and spread["p99_us"] > 190
    path = tmp_path / "cycles.npz"
    np.savez(path, compute=compute, seq=seq, t_s=t, late=np.zeros(n))
    out = subprocess.run(
        [sys.executable, str(cp.__file__), str(path), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert [w["locked"] for w in json.loads(out.stdout)["windows"]] == [True, False]
    (tmp_path / "junk.npz").write_bytes(b"not numpy")
    bad = subprocess.run(
        [sys.executable, str(cp.__file__), str(tmp_path / "junk.npz")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "not a bench loop records file" in bad.stderr
