"""OdometryConfig: the settings of :class:`~kdd_warp.odometry.pipeline.KDDOdometry` in groups, one per component,
with the paper's defaults. Every setting declares its limits beside its default."""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from .._limits import MAX_POINTS_PER_VOXEL

Mode = Literal["auto", "icp", "fpfh", "tckdd"]
Schedule = Literal["auto", "doubt", "always"]
MODES: tuple[str, ...] = get_args(Mode)
SCHEDULES: tuple[str, ...] = get_args(Schedule)


def setting(default, *, gt: float | None = None, ge: float | None = None, le: float | None = None,
            inf: bool = False, choices: tuple[str, ...] = (), why: str = "") -> Any:
    """A config field: its ``default`` and limits (``> gt``, ``>= ge``, ``<= le``; ``inf`` allowed as "off"; one of
    ``choices``; ``why``: the reason an upper limit gives in its message). None passes where the type allows it."""
    return field(default=default, metadata={"gt": gt, "ge": ge, "le": le, "inf": inf, "choices": choices, "why": why})


def _check_fields(group) -> None:
    """A config group's ``__post_init__``: every field's type and limits."""
    for f in dataclasses.fields(group):
        _check(f, getattr(group, f.name))


@dataclass
class MapConfig:
    """The voxel map (:class:`~kdd_warp.structures.voxel_map.VoxelHashMap`): voxel size v (m), points per voxel,
    surfel fit (``plane_tolerance``, ``surfel_min_points``), the smallest distance between a voxel's points (None:
    the map's default) and the TCKDD saliency gates of points and voxels (inf: off)."""

    voxel_size: float = setting(1.0, gt=0)
    max_points_per_voxel: int = setting(20, ge=1, le=MAX_POINTS_PER_VOXEL,
                                        why="every insert into a voxel scans its points")
    plane_tolerance: float = setting(0.05, gt=0)
    surfel_min_points: int = setting(6, ge=1)
    min_point_distance: float | None = setting(None, ge=0)
    point_max_uncertainty: float = setting(math.inf, gt=0, inf=True)
    voxel_max_uncertainty: float = setting(math.inf, gt=0, inf=True)

    __post_init__ = _check_fields


@dataclass
class PreprocessingConfig:
    """The sweep pass (:class:`~kdd_warp.structures.sweep.ScanPreprocessor`): the range crop (``max_range`` also
    bounds the map and the threshold), deskew, subsampling at ``alpha``·v (map points) and ``beta``·v (registration
    points), and the fewest registration points a usable sweep has."""

    max_range: float = setting(100.0, gt=0)
    min_range: float = setting(0.0, ge=0)
    alpha: float = setting(0.5, gt=0)
    beta: float = setting(1.5, gt=0)
    deskew: bool = True
    min_points: int = setting(50, ge=1)

    def __post_init__(self):
        _check_fields(self)
        if not self.min_range < self.max_range:
            raise ValueError(f"min_range must be in [0, max_range), got {self.min_range}")


@dataclass
class ThresholdConfig:
    """The adaptive threshold (:class:`~.threshold.AdaptiveThreshold`): σ before any correction, and the smallest
    correction it collects (m)."""

    initial_threshold: float = setting(2.0, gt=0)
    min_motion: float = setting(0.1, ge=0)

    __post_init__ = _check_fields


@dataclass
class ICPConfig:
    """Scan-to-map (and bootstrap) ICP: Gauss-Newton iterations and tolerance, and the surfel pair range (None: v)."""

    max_iterations: int = setting(500, ge=1)
    tolerance: float = setting(1e-4, gt=0)
    surfel_range: float | None = setting(None, ge=0)

    __post_init__ = _check_fields


@dataclass
class BootstrapConfig:
    """The bootstrap (:class:`~.bootstrap.Bootstrap`): frames 1 to ``bootstrap_frames`` are registered scan-to-scan."""

    bootstrap_frames: int = setting(3, ge=1)

    __post_init__ = _check_fields


def resolve_schedule(schedule: str, mode: str, device_type: str) -> str:
    """The front-end schedule a run takes: ``"auto"`` is ``"always"`` for the TCKDD front-end on CUDA, where it costs
    little next to the sweep, and ``"doubt"`` elsewhere (on the CPU a TCKDD pass costs ~1 s)."""
    if schedule != "auto":
        return schedule
    return "always" if mode == "tckdd" and device_type == "cuda" else "doubt"


@dataclass
class FrontEndConfig:
    """The scan-to-scan front-end (:mod:`.frontend`) and when it runs (:class:`~.policy.FrontEndPolicy`).

    ``mode``: ``"auto"`` (``"tckdd"`` when a checkpoint is given or the package ships ``tckdd_kitti.pt``, else
    ``"icp"``; the odometry resolves it), ``"icp"`` (constant velocity; FPFH only for the first motion), ``"fpfh"``
    (FPFH + RANSAC on the ``fpfh_voxel_size`` subsample) or ``"tckdd"`` (the ``tckdd_keypoints`` most salient TCKDD
    keypoints of the checkpoint ``model_path``, by default the shipped LiDAR weights, averaged over
    ``tckdd_rotations`` z-turns). ``front_end_schedule``: ``"doubt"`` runs the front-end on a sweep whose
    constant-velocity registration is in doubt, ``"always"`` on every sweep, ``"auto"`` ``"always"`` for the TCKDD
    front-end on CUDA (one replayed graph and RANSAC on the device: ~11 ms a sweep on an H100) and ``"doubt"``
    otherwise (:func:`resolve_schedule`). ``ransac_*``: RANSAC's hypotheses,
    inlier distance (m) and fewest inliers.
    """

    mode: Mode = setting("auto", choices=MODES)
    front_end_schedule: Schedule = setting("auto", choices=SCHEDULES)
    model_path: str | None = None
    tckdd_keypoints: int = setting(2000, ge=1)
    tckdd_rotations: int = setting(1, ge=1)
    fpfh_voxel_size: float = setting(2.0, gt=0)
    fpfh_normal_radius: float = setting(3.0, gt=0)
    fpfh_radius: float = setting(7.5, gt=0)
    fpfh_max_neighbors: int = setting(64, ge=1)
    ransac_hypotheses: int = setting(4000, ge=1)
    ransac_inlier_threshold: float = setting(1.0, gt=0)
    ransac_min_inliers: int = setting(20, ge=1)

    __post_init__ = _check_fields

    @property
    def weights_path(self) -> str:
        """The TCKDD checkpoint of mode ``"tckdd"``: ``model_path``, by default the shipped LiDAR weights
        (``models/weights/tckdd_kitti.pt``)."""
        return self.model_path or str(_default_weights())

    def resolved_mode(self) -> Literal["icp", "fpfh", "tckdd"]:
        """``mode`` with ``"auto"`` resolved: ``"tckdd"`` when ``model_path`` is set or the shipped weights exist,
        else ``"icp"``."""
        if self.mode != "auto":
            return self.mode
        return "tckdd" if self.model_path or _default_weights().is_file() else "icp"


@dataclass
class ValidationConfig:
    """The guess validation (:class:`~.guess.GuessValidation`): support is the share of registration points within
    ``guess_support_radius`` (m) of the map. A front-end guess wins by the factor ``1 + guess_support_margin``; a
    registration is in doubt when it moved more than ``doubt_correction`` (m) from its guess or its support is below
    ``doubt_support_ratio`` × the median of the last ``support_window`` sweeps, or turned it more than
    ``doubt_rotation`` (degrees) from its guess; below ``jump_support_ratio`` × it a sweep is an unexplained jump
    (docs/odometry.md gives how the values were chosen)."""

    guess_support_radius: float = setting(0.5, gt=0)
    guess_support_margin: float = setting(0.05, ge=0)
    doubt_support_ratio: float = setting(0.8, ge=0, le=1)
    doubt_correction: float = setting(0.5, gt=0)
    doubt_rotation: float = setting(1.0, gt=0, inf=True)
    jump_support_ratio: float = setting(0.5, ge=0, le=1)
    support_window: int = setting(5, ge=1)

    __post_init__ = _check_fields


@dataclass
class RunConfig:
    """Run-wide settings: torch's intra-op threads while a frame is registered on the CPU (Warp's CPU kernels run
    one thread; one torch thread avoids thread-pool stalls on a busy machine); None leaves torch's setting alone."""

    torch_threads: int | None = setting(1, ge=1)

    __post_init__ = _check_fields


GROUPS: dict[str, type] = {"map": MapConfig, "preprocessing": PreprocessingConfig, "threshold": ThresholdConfig,
                           "icp": ICPConfig, "bootstrap": BootstrapConfig, "front_end": FrontEndConfig,
                           "validation": ValidationConfig, "run": RunConfig}
GROUP_OF: dict[str, str] = {f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}


@dataclass(init=False)
class OdometryConfig:
    """The odometry's settings in groups (lengths in metres): ``map``, ``preprocessing``, ``threshold``, ``icp``,
    ``bootstrap``, ``front_end``, ``validation`` and ``run``, each handed to its component.

    A group is given as its config object (``OdometryConfig(map=MapConfig(voxel_size=0.5))``) or its settings flat,
    by name (``OdometryConfig(voxel_size=0.5, mode="fpfh")``): every setting name belongs to exactly one group.
    Wrong types raise ``TypeError``, values out of their limits ``ValueError``, both naming the setting.
    """

    map: MapConfig
    preprocessing: PreprocessingConfig
    threshold: ThresholdConfig
    icp: ICPConfig
    bootstrap: BootstrapConfig
    front_end: FrontEndConfig
    validation: ValidationConfig
    run: RunConfig

    def __init__(self, **values):
        flat: dict[str, dict[str, Any]] = {group: {} for group in GROUPS}
        for key, value in values.items():
            if key in GROUPS:
                if not isinstance(value, GROUPS[key]):
                    raise TypeError(f"{key} must be a {GROUPS[key].__name__}, got {type(value).__name__}")
            elif key in GROUP_OF:
                flat[GROUP_OF[key]][key] = value
            else:
                raise TypeError(_unknown([key]))
        for group, cls in GROUPS.items():
            given = values.get(group)
            setattr(self, group, cls(**flat[group]) if given is None else dataclasses.replace(given, **flat[group]))

    def replace(self, **values) -> OdometryConfig:
        """A copy with the given groups or settings (by name, as the constructor takes them) changed."""
        return OdometryConfig(**{group: getattr(self, group) for group in GROUPS}, **values)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The settings by group: ``{"map": {"voxel_size": 1.0, ...}, ...}``."""
        return {group: dataclasses.asdict(getattr(self, group)) for group in GROUPS}

    @classmethod
    def from_dict(cls, values: dict) -> OdometryConfig:
        """The config of a mapping by group (``{"map": {...}, ...}``, as :meth:`to_dict` writes) or flat (every
        setting by name, as older files were written), or both; missing settings keep their defaults. An unknown
        key is a ``ValueError`` that names it and the nearest known one."""
        flat: dict[str, Any] = {}
        for key, value in values.items():
            if key in GROUPS:
                if not isinstance(value, dict):
                    raise ValueError(f"{key} must be a mapping of its settings, got {type(value).__name__}")
                unknown = [k for k in value if GROUP_OF.get(k) != key]
                if unknown:
                    raise ValueError(_unknown(unknown, key))
                flat.update(value)
            elif key in GROUP_OF:
                flat[key] = value
            else:
                raise ValueError(_unknown([key]))
        return cls(**flat)

    def save_yaml(self, path: str | Path) -> None:
        """Write the config as YAML, by group."""
        import yaml

        Path(path).write_text(yaml.safe_dump(_plain(self.to_dict()), sort_keys=False))

    @classmethod
    def load_yaml(cls, path: str | Path) -> OdometryConfig:
        """The config of a YAML mapping (by group or flat, see :meth:`from_dict`). A YAML syntax error is a
        ``ValueError`` naming the file and line; unknown keys a ``ValueError``, wrong types a ``TypeError``."""
        import yaml

        try:
            values = yaml.safe_load(Path(path).read_text()) or {}
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
            raise ValueError(f"{where}: YAML syntax error: {getattr(e, 'problem', None) or e}") from e
        if not isinstance(values, dict):
            raise ValueError(f"{path} must hold a mapping of config keys")
        try:
            return cls.from_dict(values)
        except (TypeError, ValueError) as e:
            raise type(e)(f"{path}: {e}") from e


def _unknown(keys: list[str], group: str | None = None) -> str:
    """The message for unknown keys: each with the nearest known setting or group, where one is close."""
    known = [f.name for f in dataclasses.fields(GROUPS[group])] if group else [*GROUPS, *GROUP_OF]
    where = f" in group {group!r}" if group else ""
    hints = []
    for key in keys:
        near = difflib.get_close_matches(str(key), known, n=1)
        owner = f" (a {GROUP_OF[key]} setting)" if group and key in GROUP_OF else ""
        hints.append(f"{key!r}{owner}" + (f" (did you mean {near[0]!r}?)" if near else ""))
    return f"unknown odometry config key{'s' if len(keys) > 1 else ''}{where}: {', '.join(hints)}"


def _plain(values):
    """Numpy scalars as Python numbers (for YAML)."""
    if isinstance(values, dict):
        return {k: _plain(v) for k, v in values.items()}
    return values.item() if isinstance(values, numbers.Number) and hasattr(values, "item") else values


def _check(f: dataclasses.Field, value) -> None:
    """A ``TypeError`` unless ``value`` fits the field's annotation, a ``ValueError`` unless it keeps its limits."""
    name, annotation, limits = f.name, f.type, f.metadata
    kinds = [k.strip() for k in annotation.split("|")]
    if value is None and "None" in kinds:
        return
    if limits.get("choices"):
        if not isinstance(value, str):
            raise TypeError(f"{name} must be one of {limits['choices']}, got {type(value).__name__} {value!r}")
        if value not in limits["choices"]:
            raise ValueError(f"{name} must be one of {limits['choices']}, got {value!r}")
        return
    if value is None:
        ok = False
    elif "bool" in kinds:
        ok = isinstance(value, bool)
    elif "int" in kinds:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    elif "float" in kinds:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    else:
        ok = isinstance(value, str)
    if not ok:
        raise TypeError(f"{name} must be {annotation}, got {type(value).__name__} {value!r}")
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        return
    if math.isnan(value) or (math.isinf(value) and not limits.get("inf")):
        raise ValueError(f"{name} must be finite, got {value}")
    none = "None or " if "None" in kinds else ""
    off = " (inf: off)" if limits.get("inf") else ""
    if limits.get("gt") is not None and not value > limits["gt"]:
        raise ValueError(f"{name} must be {none}> {limits['gt']}{off}, got {value!r}")
    if limits.get("ge") is not None and not value >= limits["ge"]:
        raise ValueError(f"{name} must be {none}>= {limits['ge']}{off}, got {value!r}")
    if limits.get("le") is not None and not value <= limits["le"]:
        why = f" ({limits['why']})" if limits.get("why") else ""
        raise ValueError(f"{name} must be <= {limits['le']}{why}, got {value!r}")


def _default_weights() -> Path:
    """The shipped LiDAR TCKDD weights that make ``"tckdd"`` the default front-end."""
    from ..models.tckdd import shipped_weights

    return shipped_weights("kitti")
