import pytest

from pointcrack3d.config import (
    Config,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)
from pointcrack3d.errors import ConfigError


def test_yaml_round_trip(tmp_path):
    cfg = apply_overrides(
        Config(), ["detect.radius=0.05", "model.features=rgb", "tile.n_points=512"]
    )
    save_config(cfg, tmp_path / "c.yaml")
    back = load_config(tmp_path / "c.yaml")
    assert back == cfg
    assert back.detect.radius == 0.05 and back.model.features == ("rgb",)


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match="bogus"):
        config_from_dict({"detect": {"bogus": 1}})


def test_bad_type_is_named():
    with pytest.raises(ConfigError, match="tile.n_points"):
        config_from_dict({"tile": {"n_points": "many"}})


def test_optional_accepts_none():
    cfg = apply_overrides(Config(), ["detect.stride=0.25", "detect.stride=none"])
    assert cfg.detect.stride is None


def test_to_dict_is_plain():
    d = config_to_dict(Config())
    assert isinstance(d["model"]["radii"], list)


def test_shipped_default_config_is_the_defaults():
    from pathlib import Path

    path = Path(__file__).parent.parent / "configs" / "default.yaml"
    assert load_config(path) == Config()
