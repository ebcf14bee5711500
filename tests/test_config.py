import pytest

from vigraph.config import SimConfig, apply_overrides, dump_yaml, from_dict, load_yaml_config
from vigraph.errors import ConfigError


def test_yaml_round_trip(tmp_path):
    cfg = apply_overrides(SimConfig(), ["duration=12.5", "camera.pixel_noise=1.5",
                                        "imu.gyro_bias=[0.1, 0, 0]", "noise=false"])
    p = tmp_path / "c.yaml"
    p.write_text(dump_yaml(cfg))
    back = load_yaml_config(SimConfig, p)
    assert back == cfg
    assert back.camera.pixel_noise == 1.5 and back.imu.gyro_bias == [0.1, 0, 0] and not back.noise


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
    p = tmp_path / "bad.yaml"
    p.write_text("duration: [1\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_yaml_config(SimConfig, p)
