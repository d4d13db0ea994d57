"""The controller's one configuration (controller.config): the file round trip, refusals that
name the field, and `phrilab controller --config` with flags on top."""

from __future__ import annotations

import argparse
import dataclasses
import json
import stat
from pathlib import Path
from typing import Any

import pytest

from controller.config import (
    SUPPORTED_RATES_HZ,
    ControllerConfig,
    SimSettings,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)
from controller.errors import InputError
from controller.loop import LoopSettings
from controller.safety import SafetyLimits
from controller.trial import TrialSettings
from phrilab.commands import controller as command

STATION = ControllerConfig(
    data_dir=Path("/srv/phrilab"),
    robot="udp://10.0.0.5:7600",
    sensors="netft://10.0.0.11,10.0.0.12:49153",
    rate_hz=1000.0,
    realtime=False,
    warm_cache=False,
    max_cycles=25,
    status_period_s=0.2,
    sim=SimSettings(material="cardboard", participant="fast", seed=4, surface_m=0.18),
    limits=SafetyLimits(v_max_mps=0.2, f_max_n=90.0, x_min_m=-0.01, x_max_m=0.3),
    trial=TrialSettings(target_depth_m=0.01, timeout_s=30.0),
    loop=LoopSettings(vote_s=0.04, force_deadband_n=0.5),
)


def test_a_config_file_round_trips_every_field(tmp_path: Path) -> None:
    path = tmp_path / "station.json"
    save_config(STATION, path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600  # only its owner reads or changes limits
    raw = json.loads(path.read_text())
    assert raw["limits"]["v_max_mps"] == 0.2 and raw["data_dir"] == "/srv/phrilab"
    assert set(raw) == {f.name for f in dataclasses.fields(ControllerConfig)}
    assert load_config(path) == STATION
    assert config_from_dict(config_to_dict(STATION)) == STATION


def test_left_out_fields_take_their_defaults() -> None:
    cfg = config_from_dict({"rate_hz": 1000, "limits": {"v_max_mps": 0.1}})
    assert cfg.rate_hz == 1000.0 and cfg.limits.v_max_mps == 0.1
    assert cfg.limits.f_max_n == SafetyLimits().f_max_n and cfg.trial == TrialSettings()
    assert config_from_dict({}) == ControllerConfig()
    assert SUPPORTED_RATES_HZ == (500.0, 1000.0)


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"rate": 500}, "unknown setting 'rate'"),
        ({"limits": {"vmax": 1}}, "limits: unknown setting 'vmax'"),
        ({"rate_hz": 750}, "rate_hz: unsupported loop rate"),
        ({"rate_hz": "500"}, "rate_hz: Expected `float`, got `str`"),
        ({"realtime": 1}, "realtime: Expected `bool`, got `int`"),
        ({"max_cycles": 1.5}, "max_cycles: Expected `int`, got `float`"),
        ({"robot": "tcp://1.2.3.4:5"}, "robot: unknown robot 'tcp://1.2.3.4:5'"),
        ({"robot": "udp://1.2.3.4"}, "robot: --robot '1.2.3.4': expected HOST:PORT"),
        ({"sensors": "netft://a"}, "sensors: --sensors 'netft://a': expected two hosts"),
        ({"robot": "udp://1.2.3.4:5", "time_scale": 2}, "time_scale only applies"),
        ({"limits": {"v_max_mps": -1}}, "limits: safety limit v_max_mps must be > 0"),
        ({"limits": {"x_min_m": 1.0}}, "limits: safety workspace needs x_min_m < x_max_m"),
        ({"trial": {"target_depth_m": 0.2}}, "trial: target depth 0.2 m is beyond 50 mm"),
        ({"loop": {"memory_s": 0}}, "loop: loop setting memory_s must be > 0 s"),
        ({"sim": {"participant": "slow"}}, "sim: participant: 'slow' is not one of"),
        ({"sim": []}, "sim: expected a JSON object"),
        ([], "expected a JSON object, got list"),
    ],
)
def test_bad_values_and_unknown_keys_are_refused_naming_the_field(raw: Any, message: str) -> None:
    with pytest.raises(InputError) as info:
        config_from_dict(raw, where="station.json")
    assert str(info.value).startswith("station.json") and message in str(info.value)


def test_load_config_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read controller config"):
        load_config(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="bad.json: not valid JSON"):
        load_config(bad)
    bad.write_text('{"rate_hz": 250}')
    with pytest.raises(InputError, match=r"bad.json: rate_hz: unsupported loop rate 250"):
        load_config(bad)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    command.configure(parser)
    return parser.parse_args(argv)


def test_the_command_line_flags_override_the_file(tmp_path: Path) -> None:
    path = tmp_path / "station.json"
    save_config(dataclasses.replace(STATION, robot="sim", sensors="sim"), path)
    cfg = command.build_config(_args("--config", str(path), "--rate", "500", "--sim-seed", "9"))
    assert cfg.rate_hz == 500.0 and cfg.sim.seed == 9
    assert cfg.sim.material == "cardboard" and cfg.limits == STATION.limits  # from the file
    assert not cfg.realtime  # the file's, no flag given
    assert command.build_config(_args()) == ControllerConfig()  # no file: the defaults
    flags = command.build_config(
        _args("--robot", "sim", "--time-scale", "4", "--no-realtime", "--no-warm", "--cycles", "7")
    )
    assert (flags.time_scale, flags.realtime, flags.warm_cache, flags.max_cycles) == (
        4.0,
        False,
        False,
        7,
    )
    with pytest.raises(InputError, match="rate_hz: unsupported loop rate"):
        command.build_config(_args("--config", str(path), "--rate", "250"))
