"""OdometryConfig's boundary: every field's type (TypeError) and range (ValueError), and YAML files."""

from __future__ import annotations

import dataclasses
import math

import pytest

from kdd_warp.odometry.config import OdometryConfig

FIELDS = {f.name: f.type for f in dataclasses.fields(OdometryConfig)}


@pytest.mark.parametrize("name", sorted(FIELDS))
def test_every_field_refuses_the_wrong_type(name):
    """A string for a number, a float for an int, "no" for a bool, a number for a str: TypeError naming the field
    (never coerced: ``bool("no")`` is True)."""
    annotation = FIELDS[name]
    wrong = {"bool": "no", "int": 2.0, "float": "1.0", "str": 3}
    kind = next(k for k in ("bool", "int", "float", "str") if k in annotation)
    with pytest.raises(TypeError, match=f"{name} must be {annotation}"):
        OdometryConfig(mode="icp", **{name: wrong[kind]}) if name != "mode" else OdometryConfig(mode=3)
    if kind in ("int", "float"):
        with pytest.raises(TypeError, match=name):
            OdometryConfig(mode="icp", **{name: True})


def test_ranges():
    for name, value, message in (("tolerance", math.inf, "tolerance must be finite"),
                                 ("max_range", math.inf, "max_range must be finite"),
                                 ("voxel_size", math.nan, "voxel_size must be finite"),
                                 ("surfel_range", -1.0, "surfel_range must be None or >= 0"),
                                 ("min_point_distance", -0.1, "min_point_distance must be None or >= 0"),
                                 ("point_max_uncertainty", 0.0, "point_max_uncertainty must be > 0")):
        with pytest.raises(ValueError, match=message):
            OdometryConfig(mode="icp", **{name: value})
    c = OdometryConfig(mode="icp", point_max_uncertainty=math.inf, surfel_range=0.5, voxel_size=1, deskew=False)
    assert c.voxel_size == 1 and c.surfel_range == 0.5 and not c.deskew


def test_yaml_errors_name_the_file_and_line(tmp_path):
    path = tmp_path / "odo.yaml"
    path.write_text("voxel_size: 0.5\nmode: icp\nalpha: [0.5\n")
    with pytest.raises(ValueError, match="odo.yaml:4: YAML syntax error"):
        OdometryConfig.load_yaml(path)
    path.write_text("mode: icp\ndeskew: 'no'\n")
    with pytest.raises(TypeError, match="odo.yaml: deskew must be bool"):
        OdometryConfig.load_yaml(path)
    path.write_text("mode: icp\ndeskew: no\n")  # YAML's own boolean
    assert OdometryConfig.load_yaml(path).deskew is False


def test_numpy_scalars_are_numbers(tmp_path):
    import numpy as np

    c = OdometryConfig(mode="icp", max_points_per_voxel=np.int64(10), voxel_size=np.float32(0.5))
    c.save_yaml(tmp_path / "c.yaml")
    loaded = OdometryConfig.load_yaml(tmp_path / "c.yaml")
    assert (loaded.max_points_per_voxel, loaded.voxel_size) == (10, 0.5)
    with pytest.raises(ValueError, match="voxel_size must be finite"):
        OdometryConfig(mode="icp", voxel_size=np.float32("nan"))
