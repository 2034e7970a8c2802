"""Tests of params.yaml validation (hapticguide.config): bad values fail at once, naming the key."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from hapticguide.config import Params, ParamsError, load_params, parse_params

PARAMS_YAML = Path(__file__).parents[1] / "params.yaml"


@pytest.fixture(scope="module")
def raw() -> dict:
    """params.yaml as plain data, to be mutated per test (deep-copied)."""
    with PARAMS_YAML.open() as fh:
        return yaml.safe_load(fh)


def edited(raw: dict, dotted: str, value: object) -> dict:
    """Deep copy of ``raw`` with the key at ``dotted`` set to ``value``."""
    data = copy.deepcopy(raw)
    *parents, leaf = dotted.split(".")
    node = data
    for k in parents:
        node = node[k]
    node[leaf] = value
    return data


def error_of(data: dict, source: str = "test.yaml") -> str:
    with pytest.raises(ParamsError) as info:
        parse_params(data, source)
    return str(info.value)


def test_real_params_load() -> None:
    params = load_params(PARAMS_YAML)
    assert isinstance(params, Params)
    sim = params.sim
    assert sim.participants
    assert len(set(sim.participants)) == len(sim.participants)
    assert sim.sessions_per_participant >= 1
    assert sim.duration_s[0] <= sim.duration_s[1]
    assert sim.physics_hz >= 100
    assert sim.haptic.stiffness_n_m == 500.0
    assert sim.haptic.damping_ns_m == 30.0
    assert sim.haptic.workspace_radius_m == 0.08
    assert sim.sensors.mocap_hz > 0
    assert params.windows.obs_steps == 8
    assert params.windows.pred_steps == 12


def test_params_are_frozen() -> None:
    params = load_params(PARAMS_YAML)
    with pytest.raises(ValueError, match="frozen"):
        params.sim.seed = 2


def test_round_trip_through_model_dump(raw: dict) -> None:
    params = parse_params(raw)
    assert parse_params(params.model_dump(mode="json")) == params


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("sim.sensors.mocap_hz", -1, "greater than 0"),
        ("sim.sensors.haptic_hz", 0, "greater than 0"),
        ("sim.sensors.mocap_noise_m", -0.001, "greater than or equal to 0"),
        ("sim.participants", [], "at least 1"),
        ("sim.participants", ["p01", "p01"], "unique"),
        ("sim.participants", ["p01", "../evil"], "plain folder names"),
        ("sim.duration_s", [30.0, 20.0], "low <= high"),
        ("sim.population.arm_reach_m", [0.52, 0.40], "low <= high"),
        ("sim.duration_s", [20.0], ""),
        ("sim.sessions_per_participant", 0, "greater than or equal to 1"),
        ("sim.workers", 0, "greater than or equal to 1"),
        ("sim.physics_hz", 50, "greater than or equal to 100"),
        ("sim.robot.stop_probability", 1.5, "less than or equal to 1"),
        ("sim.haptic.stiffness_n_m", "stiff", "number"),
        ("windows.obs_steps", 0, "greater than or equal to 1"),
        ("sim.population.pace_noise_m_s", [-0.1, 0.1], "must not be negative"),
        ("sim.population.turn_noise_tau_s", [0.0, 1.0], "must be positive"),
        ("sim.population.hesitation_probability", [0.2, 1.5], "in [0, 1]"),
        ("sim.population.session_variation", -0.1, "greater than or equal to 0"),
        ("sim.sensors.depth_camera", "global_shutter", "'triggered' or 'free'"),
        ("sim.sensors.depth_exposure_ms", -1, "greater than or equal to 0"),
        ("calibration.spread_replicas", 1, "greater than or equal to 2"),
    ],
)
def test_bad_value_names_the_key(raw: dict, key: str, value: object, needle: str) -> None:
    msg = error_of(edited(raw, key, value))
    assert "test.yaml" in msg
    line = next((ln for ln in msg.splitlines() if ln.strip().startswith(f"{key}")), None)
    assert line is not None, msg
    assert needle in line


def test_triggered_camera_needs_a_tolerance_of_half_an_exposure(raw: dict) -> None:
    data = edited(edited(raw, "sim.sensors.depth_exposure_ms", 20.0), "ingest.depth_tolerance_s",
                  0.005)
    msg = error_of(data)
    assert "ingest.depth_tolerance_s" in msg and "sim.sensors.depth_exposure_ms" in msg
    # real recordings (raw_dir elsewhere) are not held to the simulated camera
    parse_params(edited(data, "ingest.raw_dir", "data/raw/robot"), "test.yaml")


@pytest.mark.parametrize("key", ["typo", "sim.typo", "sim.robot.typo", "sim.haptic.dampng_ns_m",
                                 "calibration.max_delay"])
def test_unknown_key_is_named(raw: dict, key: str) -> None:
    msg = error_of(edited(raw, key, 1))
    assert f"  {key}: unknown key" in msg.splitlines()


def test_missing_key_is_named(raw: dict) -> None:
    data = copy.deepcopy(raw)
    del data["sim"]["robot"]["wheel_base_m"]
    msg = error_of(data)
    assert "sim.robot.wheel_base_m" in msg
    assert "required" in msg.lower()


def test_every_bad_key_is_reported(raw: dict) -> None:
    data = edited(edited(raw, "sim.sensors.mocap_hz", -1), "sim.robot.typo", 1)
    msg = error_of(data)
    assert "sim.sensors.mocap_hz" in msg
    assert "sim.robot.typo" in msg


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ParamsError, match="not found") as info:
        load_params(missing)
    assert str(missing) in str(info.value)


def test_bad_file_names_the_file_and_key(raw: dict, tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(edited(raw, "sim.sensors.mocap_hz", -1)))
    with pytest.raises(ParamsError) as info:
        load_params(path)
    msg = str(info.value)
    assert msg.startswith(str(path))
    assert "sim.sensors.mocap_hz" in msg


@pytest.mark.parametrize("text", ["- a\n- b\n", "just a string\n"])
def test_top_level_must_be_a_mapping(tmp_path: Path, text: str) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ParamsError, match="mapping"):
        load_params(path)


def test_empty_file_names_missing_sections(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text("")
    with pytest.raises(ParamsError) as info:
        load_params(path)
    for section in ("sim", "windows", "calibration"):
        assert section in str(info.value)
