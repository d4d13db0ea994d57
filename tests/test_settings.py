"""Settings: defaults, precedence (overrides > environment > .env > defaults), validation,
the nested sections (the controller's own dataclasses), the controller config built from
them, the `phrilab serve` flags and the docs' table of every setting."""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

import pytest

from controller.config import ControllerConfig, SimSettings
from controller.errors import InputError
from controller.loop import LoopSettings
from controller.safety import SafetyLimits
from controller.trial import TrialSettings
from phrilab.commands import serve as serve_command
from server.settings import (
    Settings,
    controller_config,
    env_var,
    get_settings,
    setting_default,
    setting_paths,
)

DOCS = Path(__file__).resolve().parent.parent / "docs" / "server.md"


pytestmark = pytest.mark.usefixtures("clean_environment")


def test_defaults(clean_environment: Path) -> None:
    s = get_settings()
    assert s.data_dir == Path("data")
    assert s.database_url == "sqlite:///" + str(clean_environment / "data" / "phrilab.db")
    assert (s.host, s.port, s.viser_port) == ("127.0.0.1", 8000, 8080)
    assert (s.robot, s.sensors, s.rate_hz) == ("sim", "sim", 500)
    assert s.operator_token is None
    assert s.robot_endpoint is None and s.sensor_endpoints == []


def test_database_follows_data_dir(clean_environment: Path) -> None:
    s = get_settings(data_dir=clean_environment / "elsewhere")
    assert s.database_url.endswith("/elsewhere/phrilab.db")
    assert get_settings(database_url="postgresql://lab@db/phrilab").database_url == (
        "postgresql://lab@db/phrilab"
    )


def test_precedence_override_env_dotenv(
    monkeypatch: pytest.MonkeyPatch, clean_environment: Path
) -> None:
    (clean_environment / ".env").write_text(
        "PHRILAB_PORT=9000\nPHRILAB_RATE_HZ=1000\nPHRILAB_VISER_PORT=9100\nOTHER_TOOL=x\n"
    )
    monkeypatch.setenv("PHRILAB_PORT", "9001")
    s = get_settings(viser_port=None)  # None: not given on the command line
    assert (s.port, s.rate_hz, s.viser_port) == (9001, 1000, 9100)
    assert get_settings(port=9002).port == 9002


def test_secret_token_is_not_shown(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PHRILAB_OPERATOR_TOKEN", "hunter2-long-token")
    s = get_settings()
    assert s.operator_token is not None
    assert s.operator_token.get_secret_value() == "hunter2-long-token"
    assert "hunter2" not in repr(s)
    monkeypatch.setenv("PHRILAB_OPERATOR_TOKEN", " ")
    assert get_settings().operator_token is None


def test_endpoints_are_parsed() -> None:
    s = get_settings(robot="udp://192.168.0.10:30200", sensors="netft://10.0.0.5, netft://ft-h:7")
    assert s.sensors == "netft://10.0.0.5,netft://ft-h:7"
    assert s.robot_endpoint == ("192.168.0.10", 30200)
    assert s.sensor_endpoints == [("10.0.0.5", 49152), ("ft-h", 7)]
    assert get_settings(robot="udp://sim-robot.lab:5005").robot_endpoint == ("sim-robot.lab", 5005)


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"rate_hz": 750}, "rate_hz"),
        ({"port": 0}, "port"),
        ({"viser_port": 70000}, "viser_port"),
        ({"robot": "tcp://1.2.3.4:5"}, "robot"),
        ({"robot": "udp://1.2.3.4"}, "robot"),
        ({"robot": "udp://1.2.3.4:99999"}, "robot"),
        ({"sensors": "netft://a,netft://b,netft://c"}, "sensors"),
        ({"sensors": "udp://a:1"}, "sensors"),
        # one box, or IPv6: the controller's Net F/T driver cannot run them
        ({"sensors": "netft://10.0.0.5"}, "sensors: .*expected two hosts"),
        ({"sensors": "netft://10.0.0.5,netft://[::1]:7"}, "sensors"),
        ({"max_body_bytes": 0}, "max_body_bytes"),
        ({"station": "  "}, "station must be a name"),
        ({"time_scale": 0.01}, "time_scale must be 0.1-50"),
        ({"robot": "udp://1.2.3.4:5", "time_scale": 2}, "time_scale only applies"),
        ({"safety": {"v_max_mps": 0}}, "safety limit v_max_mps must be > 0"),
        ({"safety": {"v_max_mps": "fast"}}, "safety.v_max_mps: Input should be a valid number"),
        ({"safety": {"x_min_m": 0.5}}, "safety workspace needs x_min_m < x_max_m"),
        ({"safety": {"vmax": 0.1}}, "safety: unknown setting 'vmax'"),
        ({"trial": {"target_depth_m": 0.2}}, "trial: target depth 0.2 m is beyond"),
        ({"loop": {"memory_s": 0}}, "loop setting memory_s must be > 0"),
        ({"sim": {"participant": "slow"}}, "sim: participant: 'slow' is not one of"),
        ({"sim": {"seed": 1.5}}, "sim.seed: Input should be a valid integer"),
        ({"colour": "red"}, "unknown setting"),
    ],
)
def test_invalid_settings_are_refused(overrides: dict[str, object], field: str) -> None:
    with pytest.raises(InputError, match=field):
        get_settings(**overrides)


def test_nothing_is_built_at_import() -> None:
    import server.settings as module

    assert not any(isinstance(v, Settings) for v in vars(module).values())


# ---------------------------------------------------------------------------- the nested tree


def test_the_controller_sections_are_the_controllers_own_classes_and_defaults() -> None:
    s = get_settings()
    assert (type(s.sim), type(s.safety), type(s.trial), type(s.loop)) == (
        SimSettings,
        SafetyLimits,
        TrialSettings,
        LoopSettings,
    )
    assert (s.sim, s.safety, s.trial, s.loop) == (
        SimSettings(),
        SafetyLimits(),
        TrialSettings(),
        LoopSettings(),
    )
    # The station's defaults are the controller's: the factory changes only the data dir.
    defaults = ControllerConfig()
    assert controller_config(s) == dataclasses.replace(
        defaults, data_dir=Path(defaults.data_dir).resolve()
    )


def test_nested_variables_dotenv_and_overrides_merge_field_by_field(
    monkeypatch: pytest.MonkeyPatch, clean_environment: Path
) -> None:
    (clean_environment / ".env").write_text(
        "PHRILAB_SAFETY__A_MAX_MPS2=3\nPHRILAB_SAFETY__F_MAX_N=120\nPHRILAB_SIM__SEED=7\n"
    )
    monkeypatch.setenv("PHRILAB_SAFETY__F_MAX_N", "90")
    monkeypatch.setenv("phrilab_safety__x_max_m", "0.3")  # names are not case-sensitive
    monkeypatch.setenv("PHRILAB_TRIAL", '{"timeout_s": 60, "rest_s": 1}')  # a section as JSON
    monkeypatch.setenv("PHRILAB_LOOP__FORCE_DEADBAND_N", "0.5")
    monkeypatch.setenv("PHRILAB_TIME_SCALE", "4")
    monkeypatch.setenv("PHRILAB_REALTIME", "false")
    monkeypatch.setenv("PHRILAB_STATION", "bench-2")
    s = get_settings(safety={"v_max_mps": 0.2}, sim={"participant": "fast"})
    assert s.safety == SafetyLimits(v_max_mps=0.2, a_max_mps2=3.0, f_max_n=90.0, x_max_m=0.3)
    assert s.sim == SimSettings(participant="fast", seed=7)
    assert s.trial == TrialSettings(timeout_s=60.0, rest_s=1.0)
    assert s.loop == LoopSettings(force_deadband_n=0.5)
    assert (s.time_scale, s.realtime, s.station) == (4.0, False, "bench-2")
    cfg = controller_config(s)
    assert (cfg.limits, cfg.sim, cfg.trial, cfg.loop) == (s.safety, s.sim, s.trial, s.loop)
    assert (cfg.time_scale, cfg.realtime, cfg.rate_hz) == (4.0, False, 500.0)
    assert cfg.data_dir == (clean_environment / "data").resolve()


@pytest.mark.parametrize("where", ["environment", ".env"])
def test_a_misspelt_section_is_refused_not_ignored(
    where: str, monkeypatch: pytest.MonkeyPatch, clean_environment: Path
) -> None:
    if where == ".env":
        (clean_environment / ".env").write_text("PHRILAB_SAFTEY__V_MAX_MPS=0.1\n")
    else:
        monkeypatch.setenv("PHRILAB_SAFTEY__V_MAX_MPS", "0.1")
    with pytest.raises(InputError, match="unknown setting.*PHRILAB_SAFTEY__V_MAX_MPS"):
        get_settings()
    monkeypatch.delenv("PHRILAB_SAFTEY__V_MAX_MPS", raising=False)
    (clean_environment / ".env").write_text("PHRILAB_SAFETY__VMAX=0.1\n")
    with pytest.raises(InputError, match="safety: unknown setting 'vmax'"):
        get_settings()


def test_paths_and_variables() -> None:
    paths = list(setting_paths())
    assert len(paths) == len(set(paths))
    assert {"rate_hz", "safety.v_max_mps", "trial.timeout_s", "loop.memory_s"} <= set(paths)
    assert {f"safety.{f.name}" for f in dataclasses.fields(SafetyLimits)} <= set(paths)
    assert env_var("safety.v_max_mps") == "PHRILAB_SAFETY__V_MAX_MPS"
    assert env_var("rate_hz") == "PHRILAB_RATE_HZ"
    assert setting_default("safety.v_max_mps") == SafetyLimits().v_max_mps
    assert setting_default("port") == 8000


# ---------------------------------------------------------------------------- phrilab serve flags


def _serve_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    serve_command.configure(parser)
    return parser.parse_args(argv)


def test_serve_flags_set_the_tree_over_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PHRILAB_SAFETY__V_MAX_MPS", "0.25")
    monkeypatch.setenv("PHRILAB_SAFETY__F_MAX_N", "100")
    monkeypatch.setenv("PHRILAB_SIM__PARTICIPANT", "fast")
    flags = "--rate 1000 --v-max 0.1 --x-max 0.3 --sim-seed 3 --time-scale 2 --no-realtime"
    args = _serve_args(*flags.split(), "--station", "lab-a")
    s = get_settings(**serve_command.overrides(args))
    assert s.safety == SafetyLimits(v_max_mps=0.1, f_max_n=100.0, x_max_m=0.3)
    assert s.sim == SimSettings(participant="fast", seed=3)
    assert (s.rate_hz, s.time_scale, s.realtime, s.station) == (1000, 2.0, False, "lab-a")
    # No flag given: nothing overridden (the environment's and the defaults apply).
    assert serve_command.overrides(_serve_args()) == {}
    assert get_settings(**serve_command.overrides(_serve_args())).safety.v_max_mps == 0.25


def test_every_serve_flag_names_a_setting() -> None:
    paths = set(setting_paths())
    assert all(flag.path in paths for flag in serve_command.FLAGS)
    assert len({flag.flag for flag in serve_command.FLAGS}) == len(serve_command.FLAGS)


def test_phrilab_serve_names_the_invalid_setting(capsys: pytest.CaptureFixture[str]) -> None:
    from phrilab.cli import main

    assert main(["serve", "--rate", "600"]) == 2
    assert "phrilab serve: error: invalid settings: rate_hz must be 500 or 1000, not 600" in (
        capsys.readouterr().err
    )
    assert main(["serve", "--v-max", "-1"]) == 2
    assert "safety limit v_max_mps must be > 0" in capsys.readouterr().err


# ---------------------------------------------------------------------------- the docs


def _docs_rows() -> dict[str, list[str]]:
    """docs/server.md's Configuration table: setting -> its cells."""
    text = DOCS.read_text()
    section = text.split("## Configuration", 1)[1].split("\n## ", 1)[0]
    rows: dict[str, list[str]] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 5 and (name := re.fullmatch(r"`([a-z_.0-9]+)`", cells[0])):
            rows[name.group(1)] = cells
    return rows


def test_the_docs_list_every_setting_with_its_variable_flag_and_default() -> None:
    rows = _docs_rows()
    flags = {flag.path: flag.flag for flag in serve_command.FLAGS}
    flags["realtime"] = "--no-realtime"
    missing = [p for p in setting_paths() if p not in rows]
    assert not missing, f"docs/server.md, Configuration: add rows for {missing}"
    assert set(rows) <= set(setting_paths()), set(rows) - set(setting_paths())
    for path, (_, env, flag, default, *_rest) in rows.items():
        assert env == f"`{env_var(path)}`", (path, env)
        assert flag == (f"`{flags[path]}`" if path in flags else ""), (path, flag)
        value = setting_default(path)
        if path in ("station", "database_url", "operator_token"):
            assert default.startswith("("), (path, default)  # said in words
            continue
        shown = (
            str(value).lower()
            if isinstance(value, bool)
            else f"{value:g}"
            if isinstance(value, float)
            else str(value)
        )
        assert default == f"`{shown}`", (path, default, shown)
