"""OdometryConfig's boundary: every setting's type (TypeError) and range (ValueError), its groups, and YAML files
(by group, and flat as older files were written)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from kdd_warp.odometry.config import GROUP_OF, GROUPS, MapConfig, OdometryConfig

FIELDS = {f.name: f.type for cls in GROUPS.values() for f in dataclasses.fields(cls)}


@pytest.mark.parametrize("name", sorted(FIELDS))
def test_every_field_refuses_the_wrong_type(name):
    """A string for a number, a float for an int, "no" for a bool, a number for a str: TypeError naming the field
    (never coerced: ``bool("no")`` is True)."""
    annotation = FIELDS[name]
    wrong = {"bool": "no", "int": 2.0, "float": "1.0", "str": 3}
    kind = next((k for k in ("bool", "int", "float", "str") if k in annotation), "str")  # Mode, Schedule: str
    with pytest.raises(TypeError, match=f"{name} must be"):
        OdometryConfig(mode="icp", **{name: wrong[kind]}) if name != "mode" else OdometryConfig(mode=3)
    if kind in ("int", "float"):
        with pytest.raises(TypeError, match=name):
            OdometryConfig(mode="icp", **{name: True})


def test_every_setting_is_in_exactly_one_group():
    names = [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]
    assert len(names) == len(set(names)) == len(GROUP_OF) == 39
    c = OdometryConfig(voxel_size=0.5, mode="fpfh", torch_threads=None)
    assert (c.map.voxel_size, c.front_end.mode, c.run.torch_threads) == (0.5, "fpfh", None)
    assert OdometryConfig(map=MapConfig(voxel_size=0.5), max_points_per_voxel=7).map == MapConfig(0.5, 7)
    assert c.replace(voxel_size=2.0).map.voxel_size == 2.0 and c.map.voxel_size == 0.5
    with pytest.raises(TypeError, match="unknown odometry config key: 'voxel_sise' .did you mean 'voxel_size'"):
        OdometryConfig(voxel_sise=1.0)
    with pytest.raises(TypeError, match="map must be a MapConfig"):
        OdometryConfig(map={"voxel_size": 1.0})


def test_ranges():
    for name, value, message in (("tolerance", math.inf, "tolerance must be finite"),
                                 ("max_range", math.inf, "max_range must be finite"),
                                 ("voxel_size", math.nan, "voxel_size must be finite"),
                                 ("surfel_range", -1.0, "surfel_range must be None or >= 0"),
                                 ("min_point_distance", -0.1, "min_point_distance must be None or >= 0"),
                                 ("point_max_uncertainty", 0.0, "point_max_uncertainty must be > 0"),
                                 ("max_points_per_voxel", 1025, "max_points_per_voxel must be <= 1024"),
                                 ("torch_threads", 0, "torch_threads must be None or >= 1"),
                                 ("bootstrap_frames", 0, "bootstrap_frames must be >= 1"),
                                 ("front_end_schedule", "sometimes", "front_end_schedule must be one of")):
        with pytest.raises(ValueError, match=message):
            OdometryConfig(mode="icp", **{name: value})
    c = OdometryConfig(mode="icp", point_max_uncertainty=math.inf, surfel_range=0.5, voxel_size=1, deskew=False)
    assert c.map.voxel_size == 1 and c.icp.surfel_range == 0.5 and not c.preprocessing.deskew


def test_yaml_errors_name_the_file_and_line(tmp_path):
    path = tmp_path / "odo.yaml"
    path.write_text("voxel_size: 0.5\nmode: icp\nalpha: [0.5\n")
    with pytest.raises(ValueError, match="odo.yaml:4: YAML syntax error"):
        OdometryConfig.load_yaml(path)
    path.write_text("mode: icp\ndeskew: 'no'\n")
    with pytest.raises(TypeError, match="odo.yaml: deskew must be bool"):
        OdometryConfig.load_yaml(path)
    path.write_text("mode: icp\ndeskew: no\n")  # YAML's own boolean
    assert OdometryConfig.load_yaml(path).preprocessing.deskew is False


def test_yaml_by_group_and_flat(tmp_path):
    """Saved by group; a flat file (every key at the top, as older runs saved them) and a mixed one load the same
    config; unknown keys name the key, its group and the nearest known name."""
    c = OdometryConfig(voxel_size=0.5, mode="fpfh", max_range=80.0, support_window=3)
    c.save_yaml(tmp_path / "grouped.yaml")
    assert OdometryConfig.load_yaml(tmp_path / "grouped.yaml") == c
    (tmp_path / "flat.yaml").write_text("voxel_size: 0.5\nmode: fpfh\nmax_range: 80.0\nsupport_window: 3\n")
    assert OdometryConfig.load_yaml(tmp_path / "flat.yaml") == c
    (tmp_path / "mixed.yaml").write_text("map: {voxel_size: 0.5}\nmode: fpfh\nmax_range: 80.0\nsupport_window: 3\n")
    assert OdometryConfig.load_yaml(tmp_path / "mixed.yaml") == c
    for text, message in (("voxel_sise: 1.0\n", "unknown odometry config key: 'voxel_sise' .did you mean 'voxel_size'"),
                          ("map: {mode: icp}\n", "unknown odometry config key in group 'map': 'mode' .a front_end"),
                          ("map: 3\n", "map must be a mapping of its settings")):
        (tmp_path / "bad.yaml").write_text(text)
        with pytest.raises(ValueError, match=message):
            OdometryConfig.load_yaml(tmp_path / "bad.yaml")


def test_numpy_scalars_are_numbers(tmp_path):
    import numpy as np

    c = OdometryConfig(mode="icp", max_points_per_voxel=np.int64(10), voxel_size=np.float32(0.5))
    c.save_yaml(tmp_path / "c.yaml")
    loaded = OdometryConfig.load_yaml(tmp_path / "c.yaml")
    assert (loaded.map.max_points_per_voxel, loaded.map.voxel_size) == (10, 0.5)
    with pytest.raises(ValueError, match="voxel_size must be finite"):
        OdometryConfig(mode="icp", voxel_size=np.float32("nan"))
