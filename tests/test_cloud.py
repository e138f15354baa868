import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud, concatenate
from pointcrack3d.errors import BadInputError


def test_subset_keeps_every_attribute_in_order(tiny_cloud):
    idx = np.array([5, 0, 7])
    sub = tiny_cloud.subset(idx)
    assert len(sub) == 3
    np.testing.assert_array_equal(sub.xyz, tiny_cloud.xyz[idx])
    np.testing.assert_array_equal(sub.rgb, tiny_cloud.rgb[idx])
    np.testing.assert_array_equal(
        sub.fields["return_number"], tiny_cloud.fields["return_number"][idx]
    )


def test_concatenate_then_split_is_identity(tiny_cloud):
    a, b = tiny_cloud.subset(slice(0, 50)), tiny_cloud.subset(slice(50, None))
    joined = concatenate([a, b])
    for name, value in tiny_cloud.attributes().items():
        np.testing.assert_array_equal(joined.attributes()[name], value)


def test_concatenate_drops_attributes_not_everywhere(tiny_cloud):
    bare = PointCloud(xyz=np.zeros((2, 3)))
    joined = concatenate([tiny_cloud, bare])
    assert joined.rgb is None and joined.fields == {} and len(joined) == 202


def test_dtypes_are_normalised():
    c = PointCloud(xyz=[[0, 0, 0]], rgb=[[1, 2, 3]], intensity=[1], labels=[1.0])
    assert c.xyz.dtype == np.float64 and c.rgb.dtype == np.uint8
    assert c.intensity.dtype == np.float32 and c.labels.dtype == np.int32


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"xyz": np.zeros((0, 3))}, "no points"),
        ({"xyz": np.zeros((3, 2))}, "shape"),
        ({"xyz": np.array([[0, 0, np.nan]])}, "NaN"),
        ({"xyz": np.zeros((3, 3)), "rgb": np.zeros((2, 3))}, "rgb"),
        ({"xyz": np.zeros((3, 3)), "fields": {"a": np.zeros(4)}}, "field 'a'"),
    ],
)
def test_validate_names_the_problem(kwargs, message):
    with pytest.raises(BadInputError, match=message):
        PointCloud(**kwargs).validate("scan.ply")


def test_local_xyz_keeps_millimetres_in_survey_coordinates():
    xyz = np.array([[512345.6781, 7012345.1234, 101.0005], [512345.6792, 7012345.1239, 101.0001]])
    local = PointCloud(xyz=xyz).local_xyz(origin=xyz[0])
    back = local.astype(np.float64) + xyz[0]
    assert np.abs(back - xyz).max() < 1e-6


def test_every_public_verb_resolves():
    import pointcrack3d

    for name in pointcrack3d.__all__:
        assert getattr(pointcrack3d, name) is not None, name
    with pytest.raises(AttributeError):
        pointcrack3d.no_such_verb  # noqa: B018
