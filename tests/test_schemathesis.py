"""The API fuzzed against its own OpenAPI (issue 15, failure 3): schemathesis, `--checks all`,
against a real `phrilab serve` process, bounded in examples and time. No 5xx, every status
and body as the OpenAPI declares them, 405 (with a true `Allow`) for methods a path lacks.

Left out, each for a stated reason:
- the controller's commands (estop, reset, tare, restart): with no controller they answer
  503 as documented (schemathesis counts every 5xx), and they act on the robot;
- the check `positive_data_acceptance`: some rules span fields or the station's state and
  cannot be spelled in the OpenAPI (a fractional order only for `foac`, the station's safety
  bounds, exactly one of participant_id and participant_code, a model file's contents).
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from processes import start_session

pytestmark = pytest.mark.slow

MAX_EXAMPLES = 4
MAX_TIME_S = 90
EXCLUDED_PATHS = r"^/api/controller/(estop|reset|tare|restart)$"


@pytest.mark.timeout(MAX_TIME_S + 300)
def test_schemathesis_finds_no_server_error_and_no_schema_violation(
    serve_process: Callable[..., Any], tmp_path: Path
) -> None:
    server = serve_process(extra=["--no-controller", "--no-realtime", "--no-liveview"])
    start_session(server.client(), ["C1", "C2"])  # ids that exist, for the links to use
    cli = Path(sys.executable).with_name("schemathesis")
    argv = [
        str(cli),
        "run",
        f"{server.base_url}/openapi.json",
        "--header",
        f"Authorization: Bearer {server.token}",
        "--checks",
        "all",
        "--exclude-checks",
        "positive_data_acceptance",
        "--exclude-path-regex",
        EXCLUDED_PATHS,
        "--phases",
        "examples,fuzzing",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--max-time",
        str(MAX_TIME_S),
        "--seed",
        "42",
        "--workers",
        "2",
        "--request-timeout",
        "20",
        "--no-color",
        "--wait-for-schema",
        "120",
    ]
    run = subprocess.run(
        argv, capture_output=True, text=True, timeout=MAX_TIME_S + 240, cwd=tmp_path
    )
    out = run.stdout + run.stderr
    summary = out[out.rfind("SUMMARY") :] if "SUMMARY" in out else out[-4000:]
    assert "Server error" not in out, summary
    assert run.returncode == 0, out[-12000:]
    assert "Tested:" in summary, summary
