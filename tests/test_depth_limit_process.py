"""Issue 14's weak model, through the real controller process: a model trained for one epoch
on two trials, and one that says Contact whatever it sees, drive the adaptation of a real
`phrilab controller` (simulated robot, its own process, commands over the channel, records in
the trial log), and the hole stays within target + margin in every condition, RETRACT shows,
and no command pushes past the limit.

The oracle is the simulated workpiece, which the controller never sees: its surface (given
to the robot with --sim-surface) and its contact stiffness (the plywood preset), from which
the tip's depth less the elastic give bounds the hole."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from processes import controller_process, wait_for

from controller.channel import ChannelClient
from controller.conditions import library
from controller.mlp import encode_model, load_model, write_model
from controller.sim.material import PRESETS
from controller.subtask import CONTACT
from controller.trial import TrialSettings
from controller.trialfile import TrialFile, read_trial
from controller.triallog import find_log
from controller.wire import SafetyFlag, TrialPhase

pytestmark = pytest.mark.slow

SURFACE_M = 0.2
TARGET_M = 0.005
LIMIT_M = TARGET_M + TrialSettings().depth_margin_m  # 1 mm: the default margin


def _finished(log: Path) -> TrialFile | None:
    trial = read_trial(log)
    return trial if trial.finished else None


@pytest.fixture(scope="module")
def weak_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`phrilab train --epochs 1` on two simulated trials (T1, T2 of one participant)."""
    from phrilab.cli import main

    root = tmp_path_factory.mktemp("weak")
    study, model = root / "two", root / "weak.phm"
    simulate = ["simulate", "--preset", "paper-training", "--participants", "1", "--reps", "1"]
    assert main([*simulate, "--conditions", "T1,T2", "--out", str(study), "--jobs", "1"]) == 0
    assert main(["train", "--data", str(study), "--out", str(model), "--epochs", "1"]) == 0
    return model


@pytest.fixture(scope="module")
def always_contact(weak_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The weak model with its last layer replaced: Contact whatever the input (a valid
    model file, so the controller loads it as any other; the worst a classifier can do to the
    surface)."""
    weak = load_model(weak_model)
    kernels = [k.copy() for k in weak.kernels]
    biases = [b.copy() for b in weak.biases]
    kernels[-1][:] = 0.0
    biases[-1][:] = np.array([0.0, 0.0, 50.0], dtype=np.float32)  # idle, driving, contact
    data = encode_model(
        kernels,
        biases,
        mean=weak.mean,
        std=weak.std,
        window=weak.window,
        rate_hz=weak.rate_hz,
        transform=weak.transform,
        scale=weak.scale,
        info={"note": "always Contact (tests/test_depth_limit_process.py)"},
        features=weak.features,
    )
    return write_model(tmp_path_factory.mktemp("adversarial") / "always-contact.phm", data)


@pytest.mark.parametrize("which", ["one-epoch", "always-contact"])
def test_a_bad_model_in_the_controller_never_drills_past_the_limit(
    which: str, weak_model: Path, always_contact: Path, tmp_path: Path
) -> None:
    model = weak_model if which == "one-epoch" else always_contact
    if which == "one-epoch":
        assert load_model(model).header["training"]["epochs_run"] == 1
    conditions = library()
    data = tmp_path / "data"
    data.mkdir()
    with (
        controller_process(data, "--sim-surface", str(SURFACE_M)),
        ChannelClient(data) as client,
    ):
        for trial_id, name in ((1, "C1"), (2, "C2"), (3, "C3")):
            client.request(
                "arm",
                trial_id=trial_id,
                condition=conditions[name].to_dict(),
                target_depth_m=TARGET_M,
                source="model",
                model=str(model),
            )
            wait_for(
                lambda: client.request("status")["phase"] in ("done", "aborted", "faulted"),
                60.0,
                f"trial {trial_id} ({name}) to finish",
            )
    k_e = PRESETS["plywood"].k_e_npm
    false_contact = 0
    for trial_id in (1, 2, 3):
        log = find_log(data / "trials", trial_id)
        assert log is not None
        trial = wait_for(functools.partial(_finished, log), 5.0, "the log trailer")
        rec = trial.records
        assert trial.metadata["source"] == "model"
        assert trial.trailer["outcome"] == "done", trial.trailer
        assert np.any(rec["phase"] == TrialPhase.TARGET)  # RETRACT was shown
        # The controller's own depth never passes the limit by more than one cycle's travel.
        one_cycle_m = float(np.abs(rec["v_mps"]).max()) / trial.rate_hz
        assert rec["depth_m"].max() <= LIMIT_M + one_cycle_m, (trial_id, rec["depth_m"].max())
        # The oracle: the tip past the true surface, less the workpiece's elastic give under
        # the tool-side force, bounds the hole; it stays within the limit too.
        give = np.maximum(rec["f_h_n"] - rec["f_int_n"], 0.0) / k_e
        hole_bound = rec["x_m"] - SURFACE_M - give
        assert hole_bound.max() <= LIMIT_M + 0.0005, (trial_id, hole_bound.max())
        assert rec["x_m"].max() - SURFACE_M > TARGET_M - 0.001  # it drilled: not a stall
        # At or past the limit nothing commands the tool further in.
        at_limit = (rec["safety_flags"] & SafetyFlag.DEPTH_LIMIT) != 0
        assert np.all(rec["v_ref_mps"][at_limit] <= 0.0)
        false_contact += int(np.sum((rec["raw_label"] == CONTACT) & (rec["x_m"] < SURFACE_M)))
    # The model is weak where it matters (else the test proves nothing): it called Contact
    # with the bit still in free space.
    assert false_contact > 0
