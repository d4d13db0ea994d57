"""Soak: a simulated study run end to end through a real `phrilab serve` and its controller
(sim robot, fast participant, the fastest time scale the simulation allows), trial after
trial: server and controller memory (RSS) and loop misses per trial with their slopes,
`PRAGMA integrity_check`, and every trial's stored samples against the controller's trial log.

    python benchmarks/soak.py                        # 12 participants x 3 conditions x 4 reps
    python benchmarks/soak.py --participants 2 --repetitions 1 --json

The suite runs a reduced one (tests/test_soak.py); docs/reliability.md quotes the full one.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.loop import wait_for

CONDITIONS = ("C1", "C2", "C3")
MAX_TIME_SCALE = 50.0
"""The simulation's fastest (controller.config: time_scale 0.1-50)."""
TOKEN = "soak-operator-token-0123456789"
FINISHED = ("completed", "aborted", "faulted")


def rss_mb(pid: int) -> float:
    """Resident memory of a process, MB (VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def slope_per_100(values: list[float]) -> float:
    """Least-squares slope of values against their index, per 100 trials."""
    if len(values) < 2:
        return 0.0
    return float(np.polyfit(np.arange(len(values)), np.asarray(values), 1)[0] * 100.0)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def soak(
    data_dir: Path,
    participants: int = 12,
    conditions: tuple[str, ...] = CONDITIONS,
    repetitions: int = 4,
    time_scale: float = MAX_TIME_SCALE,
    trial_timeout_s: float = 120.0,
) -> dict[str, Any]:
    """Run the study; the figures (see the module docstring)."""
    import httpx

    from controller.trialfile import read_trial
    from controller.triallog import find_log

    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PHRILAB_")}
    env["PHRILAB_OPERATOR_TOKEN"] = TOKEN
    argv = [
        sys.executable,
        "-m",
        "phrilab",
        "serve",
        "--port",
        str(port),
        "--data-dir",
        str(data_dir),
        "--sim-participant",
        "fast",
        "--time-scale",
        f"{time_scale:g}",
        "--no-realtime",
        "--no-liveview",
    ]
    log = open(data_dir.parent / f"soak-serve-{port}.log", "wb")
    server = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
    base = f"http://127.0.0.1:{port}"
    client = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60.0)
    started = time.monotonic()
    server_rss: list[float] = []
    controller_rss: list[float] = []
    missed: list[int] = []
    trials: list[int] = []
    statuses: dict[str, int] = {}
    try:

        def up() -> bool:
            assert server.poll() is None, "phrilab serve exited"
            try:
                state = client.get("/api/controller").json()
            except httpx.HTTPError:
                return False
            return bool(state.get("reachable"))

        try:
            wait_for(up, 300.0, "the server and its controller")
        except RuntimeError:
            log.flush()
            tail = Path(log.name).read_text(errors="replace")[-3000:]
            raise RuntimeError(f"the server and its controller did not come up:\n{tail}") from None
        protocol = client.post(
            "/api/protocols",
            json={
                "name": "soak",
                "conditions": list(conditions),
                "repetitions": repetitions,
                "seed": 3,
            },
        )
        protocol.raise_for_status()
        for p in range(participants):
            code = f"S{p + 1:02d}"
            client.post(
                "/api/participants",
                json={"code": code, "consented_at": "2026-01-05T09:00:00Z"},
            ).raise_for_status()
            session = client.post(
                "/api/sessions",
                json={"participant_code": code, "protocol_id": protocol.json()["id"]},
            )
            session.raise_for_status()
            detail = client.post(f"/api/sessions/{session.json()['id']}/start")
            detail.raise_for_status()
            for trial in sorted(detail.json()["trials"], key=lambda t: t["slot"]):
                client.post(f"/api/trials/{trial['id']}/arm").raise_for_status()

                def ended(tid: int = trial["id"]) -> dict[str, Any] | None:
                    row = client.get(f"/api/trials/{tid}").json()
                    return row if row["status"] in FINISHED else None

                row = wait_for(ended, trial_timeout_s, f"trial {trial['id']}")
                statuses[row["status"]] = statuses.get(row["status"], 0) + 1
                trials.append(trial["id"])
                state = client.get("/api/controller").json()
                server_rss.append(rss_mb(server.pid))
                controller_rss.append(rss_mb(int(state["supervisor"]["pid"])))
                missed.append(int(((state.get("status") or {}).get("loop") or {}).get("missed", 0)))
    finally:
        client.close()
        if server.poll() is None:
            server.send_signal(signal.SIGINT)
            try:
                server.wait(timeout=60)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
        log.close()
    wall_s = time.monotonic() - started
    db = sqlite3.connect(data_dir / "phrilab.db")
    try:
        integrity = db.execute("PRAGMA integrity_check").fetchone()[0]
        stored = dict(
            db.execute(
                "SELECT trial_id, SUM(n_records) FROM sample_chunks GROUP BY trial_id"
            ).fetchall()
        )
    finally:
        db.close()
    unaccounted: dict[int, tuple[int, int]] = {}
    total_logged = 0
    for tid in trials:
        path = find_log(data_dir / "trials", tid)
        records = read_trial(path).records if path is not None else None
        logged = int((records["trial_id"] == tid).sum()) if records is not None else 0
        total_logged += logged
        if int(stored.get(tid, 0)) < logged or logged == 0:
            unaccounted[tid] = (int(stored.get(tid, 0)), logged)
    per_trial_missed = np.diff([0, *missed]).tolist()
    return {
        "study": f"{participants} x {len(conditions)} x {repetitions}",
        "trials": len(trials),
        "statuses": statuses,
        "time_scale": time_scale,
        "wall_s": round(wall_s, 1),
        "server_rss_mb": [round(server_rss[0], 1), round(server_rss[-1], 1)] if trials else [],
        "server_rss_slope_mb_per_100_trials": round(slope_per_100(server_rss[1:]), 2),
        "controller_rss_mb": [round(controller_rss[0], 1), round(controller_rss[-1], 1)]
        if trials
        else [],
        "controller_rss_slope_mb_per_100_trials": round(slope_per_100(controller_rss[1:]), 2),
        "loop_missed_total": missed[-1] if missed else 0,
        "loop_missed_slope_per_trial_per_100_trials": round(
            slope_per_100([float(m) for m in per_trial_missed]), 3
        ),
        "integrity_check": integrity,
        "samples_stored": int(sum(int(stored.get(t, 0)) for t in trials)),
        "samples_logged": total_logged,
        "trials_with_samples_unaccounted": unaccounted,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--participants", type=int, default=12)
    parser.add_argument("--repetitions", type=int, default=4)
    parser.add_argument("--conditions", default=",".join(CONDITIONS))
    parser.add_argument("--time-scale", type=float, default=MAX_TIME_SCALE)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="phrilab-soak-") as tmp:
        result = soak(
            Path(tmp) / "data",
            participants=args.participants,
            conditions=tuple(args.conditions.split(",")),
            repetitions=args.repetitions,
            time_scale=args.time_scale,
        )
    print(json.dumps(result, indent=None if args.json else 2))
    ok = result["integrity_check"] == "ok" and not result["trials_with_samples_unaccounted"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main())
