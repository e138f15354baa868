"""Per-scan scaling of colour and intensity, and the warning for a scan outside a model's range."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointcrack3d.features import (
    ROBUST_CLIP,
    FeatureNormalizer,
    RangeCheck,
    cloud_features,
    robust_scale,
)


def test_robust_scale_by_hand():
    v = np.array([1.0, 2, 3, 4, 5, 100, 3.0])  # median 3; |v - 3| = 2 1 0 1 2 97 0: MAD 1
    got = robust_scale(v)
    z = (v - 3) / 1.4826
    want = 0.5 + np.clip(z, -ROBUST_CLIP, ROBUST_CLIP) / (2 * ROBUST_CLIP)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[5] == 1.0  # the outlier is clipped, not stretching the rest


@settings(max_examples=50, deadline=None, derandomize=True)
@given(
    scale=st.floats(1e-3, 1e4),
    offset=st.floats(-1e4, 1e4),
    seed=st.integers(0, 2**16),
)
def test_robust_scale_does_not_depend_on_units(scale, offset, seed):
    v = np.random.default_rng(seed).gamma(2.0, 1.0, (500, 3))
    np.testing.assert_allclose(robust_scale(v * scale + offset), robust_scale(v), atol=1e-5)


def test_robust_scale_degenerate_columns():
    v = np.zeros((10, 3))
    v[:, 1] = 7.0
    v[:7, 2], v[7:, 2] = 1.0, [0.0, 5.0, np.nan]  # MAD 0: the IQR, then the std stand in
    got = robust_scale(v)
    assert (got[:, :2] == 0.5).all()
    assert np.isfinite(got[:, 2]).all() and got[9, 2] == 0.5  # a missing value: the median
    assert got[8, 2] > 0.5 > got[7, 2]
    assert (robust_scale(np.full(4, np.nan)) == 0.5).all()


def test_cloud_features_scaled_per_scan(tiny_cloud):
    a = cloud_features(tiny_cloud, ["rgb", "intensity"], scan_scaling="robust")
    units = tiny_cloud.subset(slice(None))
    units.intensity = tiny_cloud.intensity * 2000 + 1600  # a scanner's own units
    b = cloud_features(units, ["rgb", "intensity"], scan_scaling="robust")
    np.testing.assert_allclose(a, b, atol=1e-5)
    raw = cloud_features(units, ["rgb", "intensity"])
    assert raw[:, 3].min() >= 1600  # "none": the values as they are


def test_normalizer_records_the_rule_and_old_files_read_as_none():
    n = FeatureNormalizer.fit(np.random.default_rng(0).random((20, 2)), "robust")
    back = FeatureNormalizer.from_dict(n.to_dict())
    assert back.scan_scaling == "robust"
    np.testing.assert_array_equal(back.low, n.low)
    old = {"kind": "minmax", "low": [0.0], "high": [1.0]}
    assert FeatureNormalizer.from_dict(old).scan_scaling == "none"
    with pytest.raises(Exception, match="per-scan scaling"):
        FeatureNormalizer.from_dict({**old, "scan_scaling": "zscore"})


def test_range_check_names_the_clipped_channel():
    norm = FeatureNormalizer(np.zeros(4), np.array([255.0, 255, 255, 1]))
    check = RangeCheck(norm, ["rgb", "intensity"])
    rng = np.random.default_rng(1)
    raw = np.column_stack([rng.integers(0, 256, (100, 3)), rng.uniform(1600, 3600, 100)])
    check.add(raw[:60])
    check.add(raw[60:])
    (message,) = check.messages()
    assert message.startswith("feature 'intensity' ranges 16")
    assert "trained on 0 to 1: 100% of the values" in message
    inside = RangeCheck(norm, ["rgb", "intensity"])
    inside.add(np.column_stack([raw[:, :3], rng.uniform(0, 1.1, 100)]))  # a little over: quiet
    assert inside.messages() == []


def test_detect_warns_when_intensity_is_in_units_the_model_does_not_scale(tmp_path, capsys):
    from pointcrack3d.cli import main
    from pointcrack3d.io import write_cloud
    from pointcrack3d.synth import make_scene

    cloud = make_scene("tiny", seed=5).cloud
    cloud.intensity = cloud.intensity * 2000 + 1600
    scan = write_cloud(cloud, tmp_path / "units.ply")
    args = ["detect", str(scan), "-o", str(tmp_path / "out"), "--no-progress", "--overwrite"]
    assert main([*args, "--model", "rock"]) == 0  # the rock model takes intensity as 0..1
    err = capsys.readouterr().err
    assert "warning:" in err and "feature 'intensity' ranges 16" in err
    assert "clipped" in err and "Traceback" not in err
    assert main(args) == 0  # the default scales it per scan: nothing to warn of
    assert "warning:" not in capsys.readouterr().err
