import dataclasses

import pytest
import yaml

from vigraph.config import (RunConfig, SimConfig, SmootherConfig, apply_overrides, dump_yaml, from_dict,
                            load_yaml_config, to_dict, with_values)
from vigraph.errors import ConfigError


def test_yaml_round_trip(tmp_path):
    cfg = apply_overrides(SimConfig(), ["duration=12.5", "camera.pixel_noise=1.5",
                                        "imu.gyro_bias=[0.1, 0, 0]", "noise=false"])
    p = tmp_path / "c.yaml"
    p.write_text(dump_yaml(cfg))
    back = load_yaml_config(SimConfig, p)
    assert back == cfg
    assert back.camera.pixel_noise == 1.5 and back.imu.gyro_bias == (0.1, 0.0, 0.0) and not back.noise
    run = with_values(RunConfig(), {"backend": "msckf", "klt.max_features": 200, "gravity": 9.80665})
    p.write_text(dump_yaml(run))
    assert load_yaml_config(RunConfig, p) == run


def test_unknown_and_badly_typed_keys_raise(tmp_path):
    with pytest.raises(ConfigError, match="unknown key 'camera.pixle_noise'"):
        from_dict(SimConfig, {"camera": {"pixle_noise": 1}})
    with pytest.raises(ConfigError, match="unknown key"):
        apply_overrides(SimConfig(), ["nonsense=1"])
    with pytest.raises(ConfigError, match="expected a number"):
        apply_overrides(SimConfig(), ["duration=abc"])
    with pytest.raises(ConfigError, match="expected true or false"):
        apply_overrides(SimConfig(), ["noise=3"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(SimConfig(), ["duration"])
    with pytest.raises(ConfigError, match="list of 3 numbers"):
        apply_overrides(SimConfig(), ["imu.gyro_bias=[1, 2]"])
    p = tmp_path / "bad.yaml"
    p.write_text("duration: [1\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_yaml_config(SimConfig, p)


@pytest.mark.parametrize("key, value, allowed", [
    ("backend", "smoothr", "smoother, msckf, graph-msckf, imu-only"),
    ("smoother.mode", "isam3", "isam2, fixed-lag, batch"),
    ("smoother.keyframe", "often", "every, time, parallax"),
    ("graph_msckf.factors", "ekf", "smoother, msckf"),
])
def test_enumerations_are_checked_when_read(tmp_path, key, value, allowed):
    """A typo is one error naming the key and the allowed values, from --set and from YAML."""
    with pytest.raises(ConfigError, match=f"^{key}: '{value}' is not one of {allowed}$"):
        apply_overrides(RunConfig(), [f"{key}={value}"])
    section, _, leaf = key.rpartition(".")
    data = {section: {leaf: value}} if section else {leaf: value}
    p = tmp_path / "run.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=f"run.yaml: {key}: '{value}' is not one of"):
        load_yaml_config(RunConfig, p)


def test_sections_are_frozen_and_checked_on_construction():
    cfg = RunConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.backend = "msckf"  # type: ignore[misc]
    with pytest.raises(ConfigError, match="SmootherConfig.mode: 'isam3'"):
        SmootherConfig(mode="isam3")
    with pytest.raises(ConfigError, match="RunConfig.backend"):
        dataclasses.replace(cfg, backend="nope")
    changed = with_values(cfg, {"init.pixel_noise": 0.5})
    assert changed.init.pixel_noise == 0.5 and cfg.init.pixel_noise == 1.0  # a copy


def test_gravity_and_klt_belong_to_the_run():
    d = to_dict(RunConfig())
    assert d["gravity"] == 9.81 and "gravity" not in d["init"]
    assert apply_overrides(RunConfig(), ["klt.max_features=200"]).klt.max_features == 200


@pytest.mark.parametrize("key, value, message", [
    ("klt.max_features", -5, "klt.max_features: -5 is not >= 1"),
    ("msckf.pixel_noise", -1, "msckf.pixel_noise: -1.0 is not > 0"),
    ("duration", -3, "duration: -3.0 is not >= 0"),
    ("t0", -5, "t0: -5.0 is not >= 0"),
    ("gravity", 0, "gravity: 0.0 is not in (0, 100]"),
    ("gravity", float("nan"), "gravity: nan is not a finite number"),
    ("init.accel_bias_prior", [0, float("inf"), 0], "init.accel_bias_prior: inf is not a finite number"),
    ("msckf.chi2_prob", 1.5, "msckf.chi2_prob: 1.5 is not in (0, 1]"),
    ("init.ransac_min_iterations", 500, "init: ransac_min_iterations (500) is more than ransac_iterations"),
    ("smoother.max_factor_keyframes", 1, "smoother: max_factor_keyframes: 1 keyframe"),
    ("camera.time_offset_search_s", 0, "camera.time_offset_search_s: 0.0 is not in (0, 1]"),
])
def test_every_value_is_range_checked_when_read(key, value, message, tmp_path):
    """Every number of the run's configuration has a range, checked when --set or the YAML is
    read (before any work), with the dotted key in the one-line error."""
    from vigraph.config import RunConfig, load_yaml_config, with_values
    from vigraph.errors import ConfigError
    with pytest.raises(ConfigError) as e:
        with_values(RunConfig(), {key: value})
    assert message in str(e.value)
    *parents, leaf = key.split(".")
    doc = {leaf: value}
    for p in reversed(parents):
        doc = {p: doc}
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match="c.yaml: "):
        load_yaml_config(RunConfig, tmp_path / "c.yaml")


def test_every_number_has_a_range():
    """No number of any section is left unchecked beyond finiteness by accident: each int and
    float field carries a Range, except those where any finite value is meaningful."""
    import dataclasses
    import typing

    from vigraph import config as c
    free = {"ImuSimConfig.gyro_bias", "ImuSimConfig.accel_bias", "CameraSimConfig.time_offset_s",
            "SeedRandomConfig.mu_a", "SeedRandomConfig.v0", "CircleConfig.height", "CircleConfig.pillar_x",
            "CircleConfig.pillar_y", "InitConfig.accel_bias_prior", "InitConfig.gyro_bias_prior",
            "CameraRunConfig.time_offset_s"}
    sections = [v for v in vars(c).values() if isinstance(v, type) and issubclass(v, c._Section) and v is not c._Section]
    missing = []
    for cls in sections:
        hints = typing.get_type_hints(cls, include_extras=True)
        plain = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = plain[f.name]
            tp = next((a for a in typing.get_args(tp) if a is not type(None)), tp) if typing.get_origin(tp) is typing.Union else tp
            if tp in (int, float) and "Range(" not in repr(hints[f.name]) and f"{cls.__name__}.{f.name}" not in free:
                missing.append(f"{cls.__name__}.{f.name}")
    assert missing == []


def test_yaml_numbers_without_a_dot_are_numbers():
    from vigraph.config import RunConfig, apply_overrides
    assert apply_overrides(RunConfig(), ["msckf.pixel_noise=1e-5"]).msckf.pixel_noise == 1e-5
