"""The browser's constants (ui/generated/wire.js) against the Python definitions they are
generated from: the file is not stale, node reads the same values Python has, and no ui/*.js
keeps a hand copy of them."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from controller import subtask
from controller.wire import STOPPING_FLAGS, SafetyFlag, TrialPhase
from phrilab.cli import main as cli
from server import ui_constants
from server.messages import CLIENT_MESSAGES, SERVER_MESSAGES, message_type

UI = Path(__file__).resolve().parent.parent / "ui"


def test_the_generated_file_is_not_stale() -> None:
    assert not ui_constants.stale(), "ui/generated/wire.js is stale: run `phrilab gen-ui`"
    assert cli(["gen-ui", "--check"]) == 0


def test_a_changed_or_missing_file_is_stale_and_regenerated(tmp_path: Path) -> None:
    out = tmp_path / "generated" / "wire.js"
    assert ui_constants.stale(out)
    assert cli(["gen-ui", "--out", str(out)]) == 0
    assert not ui_constants.stale(out)
    out.write_text(out.read_text().replace('"E-STOP"', '"STOP"'))
    assert ui_constants.stale(out)
    assert cli(["gen-ui", "--check", "--out", str(out)]) == 1
    assert ui_constants.write(out) and not ui_constants.write(out)  # the second: unchanged


def test_every_safety_flag_needs_a_name(monkeypatch: pytest.MonkeyPatch) -> None:
    partial = {f: t for f, t in ui_constants.SAFETY_TEXT.items() if f is not SafetyFlag.PASSIVITY}
    monkeypatch.setattr(ui_constants, "SAFETY_TEXT", partial)
    with pytest.raises(ValueError, match="PASSIVITY"):
        ui_constants.render()


@pytest.mark.skipif(shutil.which("node") is None, reason="needs node")
def test_node_reads_the_values_python_has() -> None:
    script = "import * as w from './generated/wire.js';console.log(JSON.stringify(w));"
    done = subprocess.run(
        ["node", "--input-type=module", "-e", script],
        cwd=UI,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    js = json.loads(done.stdout)
    assert js["PHASES"] == [p.name.lower() for p in sorted(TrialPhase)]
    assert js["RUNNING_PHASES"] == [p.name.lower() for p in TrialPhase if p.running]
    assert js["PHASE"]["CONTACT"] == int(TrialPhase.CONTACT)
    assert js["ESTOP_BIT"] == int(SafetyFlag.ESTOP) == js["SAFETY_FLAGS"]["ESTOP"]
    assert js["STOPPING_FLAGS"] == int(STOPPING_FLAGS)
    assert {int(bit) for bit in js["SAFETY_NAMES"]} == {int(f) for f in SafetyFlag if f}
    assert js["SUBTASKS"] == list(subtask.NAMES) and js["SUBTASK_UNKNOWN"] == subtask.UNKNOWN
    types = {message_type(m) for m in (*SERVER_MESSAGES, *CLIENT_MESSAGES)}
    assert set(js["MESSAGE"].values()) == types and js["CLOSE_UNAUTHORIZED"] == 4401


# The generated names, and literals only a hand copy would hold.
HAND_COPIES = (
    "const ESTOP_BIT =",
    "const SAFETY_NAMES =",
    "const PHASES =",
    '"velocity limit"',
    '"none", "homing"',
    '["armed", "running"]',
    "=== 4401",
    '"Idle", "Driving", "Contact"',
    "const RESULTS_STATE =",
    '"computing", "waiting"',
)


@pytest.mark.parametrize("path", sorted(UI.glob("*.js")), ids=lambda p: p.name)
def test_no_ui_file_keeps_a_hand_copy(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    found = [copy for copy in HAND_COPIES if copy in text]
    assert not found, f"{path.name} copies {found}: import them from ./generated/wire.js"
