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


def test_shipped_default_config_is_generated_from_the_dataclasses():
    """configs/default.yaml lists every key of every stage, and nothing else."""
    from dataclasses import fields
    from pathlib import Path
    from typing import get_type_hints

    import yaml

    from pointcrack3d.config import default_yaml

    path = Path(__file__).parent.parent / "configs" / "default.yaml"
    assert path.read_text() == default_yaml(), "run: python scripts/default_config.py"
    shipped = yaml.safe_load(path.read_text())
    assert set(shipped) == {f.name for f in fields(Config)}
    for name, cls in get_type_hints(Config).items():
        assert set(shipped[name]) == {f.name for f in fields(cls)}, name


def test_detection_params_refuse_bad_values_by_name():
    from pointcrack3d.config import DetectionParams

    assert DetectionParams() == DetectionParams(0.59, 0.04, 20, 0.0, 0.0, 0.0)
    ok = DetectionParams(0.4, 0.02, 5, 0.45, 0.5, 45, n_points=2048)
    assert isinstance(ok.split_angle, float) and ok.seeded
    assert not DetectionParams().seeded
    for kwargs, name in (
        ({"threshold": 0.0}, "threshold"),
        ({"threshold": 1.0}, "threshold"),
        ({"threshold": "0.5"}, "threshold"),
        ({"radius": 0.0}, "radius"),
        ({"radius": float("inf")}, "radius"),
        ({"min_points": 0}, "min_points"),
        ({"min_points": 2.5}, "min_points"),
        ({"min_points": True}, "min_points"),
        ({"min_mean_prob": 1.5}, "min_mean_prob"),
        ({"min_mean_prob": -0.1}, "min_mean_prob"),
        ({"seed_threshold": 0.5}, "seed_threshold"),  # at or below Δ_H 0.59
        ({"seed_threshold": 1.2}, "seed_threshold"),
        ({"split_angle": 90.0}, "split_angle"),
        ({"split_angle": float("nan")}, "split_angle"),
        ({"stride": 0.0}, "stride"),
        ({"n_points": 0}, "n_points"),
    ):
        with pytest.raises(ConfigError, match=name):
            DetectionParams(**kwargs)


def test_detect_config_overrides_every_detection_value():
    """Each detection value can be set in the detect stage (None = the model's own)."""
    from dataclasses import fields

    from pointcrack3d.config import DetectConfig, DetectionParams

    names = [f.name for f in fields(DetectionParams)]
    assert set(names) <= {f.name for f in fields(DetectConfig)}
    assert all(getattr(DetectConfig(), n) is None for n in names)
    model = DetectionParams(0.4, 0.02, 5, seed_threshold=0.5)
    assert DetectConfig().resolve(model) == model
    assert DetectConfig(radius=0.05).resolve(model).radius == 0.05
    assert DetectConfig().resolve(None) == DetectionParams()
    with pytest.raises(ConfigError, match="seed_threshold"):
        DetectConfig(threshold=0.6).resolve(model)  # Δ_S 0.5 is then below Δ_H


def test_every_config_option_of_the_cli_names_a_real_key():
    """Options are made from the dataclass fields: their keys exist and their help says which."""
    import argparse

    from pointcrack3d.cli import build_parser
    from pointcrack3d.cli.options import config_field

    parser = build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    seen = 0
    for name, sub in subs.choices.items():
        for action in sub._actions:
            if action.dest.startswith("config:"):
                key = action.dest.removeprefix("config:")
                config_field(key)  # raises for a key that does not exist
                assert f"[{key}]" in action.help, (name, action.option_strings)
                assert action.default is None
                seen += 1
    assert seen >= 20
    with pytest.raises(ConfigError, match="detect.bogus"):
        config_field("detect.bogus")


def test_cli_option_values_land_on_their_keys():
    from pointcrack3d.cli import build_parser
    from pointcrack3d.cli.options import resolve_config

    args = build_parser().parse_args(
        ["detect", "scan.ply", "-o", "out", "--radius", "0.05", "--tile-points", "512"]
    )
    config = resolve_config(args)
    assert (config.detect.radius, config.detect.n_points) == (0.05, 512)
    assert config.detect.threshold is None


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["synth", "{tmp}/s.ply", "--seed", "-1"], "synth.seed must be >= 0, got -1"),
        (["train", "{scan}", "-o", "{tmp}/run", "--seed", "-1"], "train.seed must be >= 0"),
        (["train", "{scan}", "-o", "{tmp}/run", "--epochs", "0"], "train.epochs must be >= 1"),
        (["train", "{scan}", "-o", "{tmp}/run", "--set", "train.lr=-1"], "train.lr must be >= 0"),
        (["train", "{scan}", "-o", "{tmp}/run", "--set", "train.batch_size=0"], "batch_size"),
        (["detect", "{scan}", "-o", "{tmp}/out", "--set", "detect.batch_size=-3"], "batch_size"),
        (["detect", "{scan}", "-o", "{tmp}/out", "--threshold", "0"], "threshold"),
        (["evaluate", "{scan}", "--wide", "-1"], "--wide must be > 0"),
        (["evaluate", "{scan}", "--alpha", "0"], "--alpha must be in (0, 1]"),
    ],
)
def test_values_out_of_range_are_refused_in_one_line_before_any_work(tmp_path, capsys, argv, words):
    import numpy as np

    from pointcrack3d.cli import main
    from pointcrack3d.cloud import PointCloud
    from pointcrack3d.io import write_cloud

    xyz = np.random.default_rng(0).random((50, 3))
    scan = write_cloud(PointCloud(xyz=xyz, labels=np.ones(50, np.int32)), tmp_path / "scan.ply")
    args = [a.format(tmp=tmp_path, scan=scan) for a in argv]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.ply"]  # nothing written


def test_paper_config_holds_the_papers_training_values():
    from pathlib import Path

    from pointcrack3d.config import load_config

    cfg = load_config(Path(__file__).parent.parent / "configs" / "paper.yaml")
    assert (cfg.tile.size, cfg.tile.n_points) == (0.5, 2048)
    assert cfg.model.width == 1.0 and cfg.model.features == ("rgb", "intensity")
    assert cfg.model.n_centroids == (2048, 512, 128, 32)
    t = cfg.train
    assert (t.epochs, t.lr, t.lr_step, t.lr_gamma, t.batch_size) == (101, 0.01, 10, 0.5, 5)
    assert (t.gamma, t.alpha, t.loss, t.augment_copies) == (4.0, 0.75, "focal", 10)
    assert t.negatives == 0.0 and t.crack_balance == 0.0
