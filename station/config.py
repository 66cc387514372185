"""The station file and the species profiles, validated on load.

A station file says what hardware this box has and where it is (serial URLs, Modbus
unit, cameras with their lens, sensor and nominal pose, lights, calibration block, data
directory). A profile says how to scan and measure one kind of plant (step angle, views,
settle thresholds, exposure, calibration age). Both are YAML; see docs/config.md.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from station.camera_model import Intrinsics, Pose
from station.schema import ConfigError, compose_file, load_node, load_yaml, root_keys, to_plain

__all__ = ["ConfigError", "StationConfig", "Profile", "load_station", "load_profile",
           "load_any", "to_plain", "PROFILES", "DEFAULT_STATION", "DEFAULT_PROFILE"]

# The shipped station file and profile: the defaults of the commands and the benches
# (here, below both, so that a bench need not import a command for them).
PROFILES = Path(__file__).resolve().parents[1] / "profiles"
DEFAULT_STATION = PROFILES / "station-sim.yaml"
DEFAULT_PROFILE = PROFILES / "massoniana-1y.yaml"


def _pos(x: float = 0.0) -> dict:
    return {"min": x}


@dataclass(frozen=True)
class TurntableConfig:
    url: str = field(metadata={"url": True})
    unit_id: int = field(default=1, metadata={"min": 1, "max": 247})
    baudrate: int = field(default=115200, metadata=_pos(1200))
    timeout_s: float = field(default=0.3, metadata=_pos(0.01))
    retries: int = field(default=3, metadata=_pos(0))
    poll_interval_s: float = field(default=0.02, metadata=_pos(0.001))
    arrival_tolerance_deg: float = field(default=0.05, metadata=_pos(0.0))
    move_timeout_s: float = field(default=10.0, metadata=_pos(0.1))
    max_correction_attempts: int = field(default=2, metadata=_pos(0))
    max_speed_dps: float = field(default=60.0, metadata=_pos(0.1))
    max_accel_dps2: float = field(default=240.0, metadata=_pos(0.1))
    axis_position_mm: tuple[float, float] = (0.0, 0.0)  # expected axis (x, z) in the station frame
    axis_tolerance_mm: float = field(default=15.0, metadata=_pos(0.0))
    # How the platter turns, seen from above, as the encoder angle grows (calibrate turntable).
    direction: Literal["ccw", "cw"] = "ccw"


@dataclass(frozen=True)
class PanelConfig:
    url: str = field(metadata={"url": True})
    width: int = field(default=20, metadata={"min": 8, "max": 40})
    lines: int = field(default=4, metadata={"min": 1, "max": 4})


@dataclass(frozen=True)
class LightsConfig:
    channels: dict[str, int] = field(default_factory=lambda: {"left": 0, "right": 1})


@dataclass(frozen=True)
class CameraConfig:
    name: str
    driver: Literal["genicam", "sim"]
    width: int = field(metadata={"min": 16, "max": 16384})
    height: int = field(metadata={"min": 16, "max": 16384})
    focal_mm: float = field(metadata=_pos(0.5))
    pixel_um: float = field(metadata=_pos(0.1))
    position_mm: tuple[float, float, float]
    look_at_mm: tuple[float, float, float]
    cti: Path | None = None
    device: str | None = None
    pixel_format: str | None = None
    exposure_us: float | None = None
    focal_tolerance_rel: float = field(default=0.05, metadata={"min": 0.0, "max": 1.0})

    def __post_init__(self) -> None:
        if self.driver == "genicam" and self.cti is None:
            raise ValueError(f"camera {self.name!r}: driver 'genicam' needs 'cti' (path of a GenTL producer)")

    def nominal_intrinsics(self) -> Intrinsics:
        """What the lens and sensor datasheets predict: no distortion, centred."""
        return Intrinsics.from_lens(self.width, self.height, self.focal_mm, self.pixel_um)

    def nominal_pose(self) -> Pose:
        return Pose.look_at(self.position_mm, self.look_at_mm)


@dataclass(frozen=True)
class SimCameraConfig:
    """One simulated camera's true lens: the station does not know it, calibration finds it."""

    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1 k2 p1 p2 k3
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # at the camera's width x height


@dataclass(frozen=True)
class SimConfig:
    """The `sim:` section: read only by the simulator (`station sim`, `--sim`); a real
    station leaves it out (docs/config.md)."""

    # seed of the true camera poses (nominal + up to 3 mm / 0.4 deg), the same for
    # calibration and scanning (firmware_sim.station.true_cameras)
    seed: int = field(default=0, metadata=_pos(0))
    cameras: dict[str, SimCameraConfig] = field(default_factory=dict)

    def camera(self, name: str) -> SimCameraConfig:
        """The true lens of camera `name` (an ideal one where the section names none)."""
        return self.cameras.get(name, SimCameraConfig())


class ConfigDeprecationWarning(FutureWarning):
    """An old station file key that still loads (shown by default, unlike DeprecationWarning)."""


@dataclass(frozen=True)
class BlockConfig:
    """The calibration block of known size that stands on the platter (metric scale)."""

    size_mm: tuple[float, float, float] = (40.0, 60.0, 30.0)  # width (x), height (y), depth (z)
    position_mm: tuple[float, float] = (95.0, 0.0)  # centre (x, z) on the platter at angle 0
    rotation_deg: float = 0.0


@dataclass(frozen=True)
class CalibrationConfig:
    board_squares: tuple[int, int] = (5, 4)
    board_square_mm: float = field(default=20.0, metadata=_pos(1.0))
    min_images: int = field(default=15, metadata=_pos(4))
    max_rms_px: float = field(default=0.5, metadata=_pos(0.01))
    max_age_days: float = field(default=180.0, metadata=_pos(0.0))
    # "auto" (chosen from the views) or forced, e.g. "focal", "focal+k1+centre" (docs/calibration-format.md)
    intrinsics_model: str = "auto"

    def __post_init__(self) -> None:
        parts = self.intrinsics_model.strip().lower().split("+")
        ok = {"k1", "centre", "tangential", "k2"}
        if self.intrinsics_model.strip().lower() != "auto" and (
                parts[0] != "focal" or not set(parts[1:]) <= ok or len(set(parts)) != len(parts)):
            raise ValueError(f"intrinsics_model: expected 'auto' or 'focal' followed by any of +k1, +centre, "
                             f"+tangential, +k2, got {self.intrinsics_model!r}")


def _processing_url(kind: str):
    from station.processing import urls

    if kind == "queue":
        return ("a processing queue URL", urls.queue_url_problem)
    return ("a shared storage path or s3:// URL", urls.storage_url_problem)


@dataclass(frozen=True)
class ProcessingConfig:
    """Where processing runs (docs/processing-farm.md): the local SQLite queue, or a farm."""
    queue: str = field(default="sqlite://", metadata={"check": _processing_url("queue")})
    storage: str | None = field(default=None, metadata={"check": _processing_url("storage")})

    def __post_init__(self) -> None:
        if self.queue.startswith("celery") and not self.storage:
            raise ValueError("processing.storage: required with a celery queue (a path every machine "
                             "mounts, or s3://BUCKET/PREFIX): the farm's workers read the scans there")


@dataclass(frozen=True)
class StationConfig:
    name: str
    turntable: TurntableConfig
    cameras: tuple[CameraConfig, ...]
    data_dir: Path = Path("station-data")
    panel: PanelConfig | None = None
    lights: LightsConfig = field(default_factory=LightsConfig)
    calibration_block: BlockConfig = field(default_factory=BlockConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    processing: ProcessingConfig = field(default_factory=ProcessingConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("cameras: expected at least one camera")
        names = Counter(c.name for c in self.cameras)
        dupes = sorted(n for n, k in names.items() if k > 1)
        if dupes:
            raise ValueError(f"cameras: names must be unique, repeated: {', '.join(dupes)}")
        stray = sorted(set(self.sim.cameras) - set(names))
        if stray:
            raise ValueError(f"sim.cameras: no camera named {', '.join(map(repr, stray))} in cameras "
                             f"(cameras: {', '.join(names)})")

    def camera(self, name: str) -> CameraConfig:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"no camera {name!r} in station {self.name!r} "
                       f"(cameras: {', '.join(c.name for c in self.cameras)})")


@dataclass(frozen=True)
class ScanConfig:
    step_deg: float = field(default=5.0, metadata={"min": 0.1, "max": 360.0})
    views: int = field(default=72, metadata={"min": 1, "max": 3600})
    speed_dps: float = field(default=45.0, metadata=_pos(0.1))
    accel_dps2: float = field(default=180.0, metadata=_pos(0.1))
    # input shaping of every move once the seedling's sway is identified (station/shaping.py)
    shaper: Literal["none", "zv", "zvd", "ei"] = "none"
    shaper_min_motion: float = field(default=0.5, metadata={"min": 0.0})  # x threshold: below, no shaping


@dataclass(frozen=True)
class SettleConfig:
    mode: Literal["adaptive", "fixed", "predictive"] = "adaptive"
    threshold_px: float = field(default=0.3, metadata=_pos(0.0))
    consecutive_frames: int = field(default=3, metadata=_pos(1))
    frame_interval_s: float = field(default=0.05, metadata=_pos(0.001))
    max_wait_s: float = field(default=8.0, metadata=_pos(0.0))
    fixed_delay_s: float = field(default=3.0, metadata=_pos(0.0))
    # predictive: the cameras' frame period and exposure while settling (fast enough for
    # the stiffest seedling; the gain makes up for the shorter exposure)
    sample_interval_s: float = field(default=0.01, metadata=_pos(0.001))
    exposure_us: float = field(default=5000.0, metadata=_pos(1.0))
    fit_margin: float = field(default=0.75, metadata={"min": 0.05, "max": 1.0})  # crown vs stem tip
    # predictive: the fit's tuned constants (docs/settle.md "Identification")
    fit_confidence: float = field(default=1.0, metadata={"min": 0.0, "max": 6.0})  # sd of the amplitude allowed for
    identify_periods: float = field(default=2.5, metadata={"min": 1.0, "max": 20.0})  # watched on the first step
    damping_prior: float = field(default=0.06, metadata={"min": 0.002, "max": 0.7})  # the species' damping ratio
    damping_prior_sd: float = field(default=0.02, metadata={"min": 0.001, "max": 1.0})  # its spread
    max_sway_hz: float = field(default=15.0, metadata=_pos(0.1))  # stiffest sway expected: aliasing warning

    def camera_frame_interval_s(self) -> float:
        """The frame period the cameras must deliver while settling (simulated cameras are
        built with it)."""
        return self.sample_interval_s if self.mode == "predictive" else self.frame_interval_s


@dataclass(frozen=True)
class CaptureConfig:
    exposure_us: float = field(default=20000.0, metadata=_pos(1.0))
    gain_db: float = field(default=0.0, metadata=_pos(0.0))
    lights: tuple[str, ...] = ("left", "right")
    image_format: Literal["png"] = "png"


# the traits a grade may put thresholds on (stages/traits.json keys; docs/traits.md)
GRADE_TRAITS = ("plant_height_mm", "ground_diameter_mm", "stem_length_mm", "height_diameter_ratio",
                "leaf_area_mm2", "crown_width_mm", "crown_height_mm")


@dataclass(frozen=True)
class GradeRule:
    """One grade: the plant gets it when every trait named is within [min, max]."""

    name: str
    min: dict[str, float] = field(default_factory=dict)
    max: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        bad = sorted({k for k in (*self.min, *self.max) if k not in GRADE_TRAITS})
        if bad:
            raise ValueError(f"grade {self.name!r}: unknown trait(s) {', '.join(bad)} (expected one of: "
                             f"{', '.join(GRADE_TRAITS)})")
        if not self.min and not self.max:
            raise ValueError(f"grade {self.name!r}: no thresholds (give min: and/or max:)")


@dataclass(frozen=True)
class GradingConfig:
    """Grades tried in order; the first whose thresholds all hold is the plant's grade.
    The values are the nursery's to set (docs/config.md); `example: true` marks shipped ones."""

    grades: tuple[GradeRule, ...] = ()
    otherwise: str = "below grade"
    example: bool = False

    def __post_init__(self) -> None:
        names = [g.name for g in self.grades]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"grades: name(s) given twice: {', '.join(dup)}")


@dataclass(frozen=True)
class TraitsConfig:
    leaf_area: bool = False
    ground_slice_mm: float = field(default=5.0, metadata=_pos(0.1))
    grading: GradingConfig | None = None


@dataclass(frozen=True)
class CleanConfig:
    """Cloud cleaning (docs/config.md): background colour (the masks' box,
    `reconstruct.background_*_rgb`), the hull's lid over the soil, SOR k = 6."""

    # removed: the cleaning uses reconstruct.background_min_rgb / background_max_rgb; still
    # read so that the profile copies in older scan folders load (they must then match)
    background_rgb_min: tuple[int, int, int] | None = None
    background_rgb_max: tuple[int, int, int] | None = None
    drop_lid: bool = True  # remove the visual hull's lid over the soil inside the rim
    # Statistical Outlier Removal off by default: on carved clouds it removes only true
    # surface (tuning seed 102: the removed points lie 0.25 mm from the truth, the cloud's
    # mean is 1.2 mm), above all the needle tips at the leader (height -5.5 % -> -2.8 %)
    sor: bool = False
    sor_neighbours: int = field(default=6, metadata={"min": 1, "max": 100})
    sor_std_ratio: float = field(default=2.0, metadata=_pos(0.1))
    voxel_mm: float = field(default=0.0, metadata=_pos(0.0))  # 0: no down-sampling


@dataclass(frozen=True)
class QcConfig:
    """Thresholds of the automatic reconstruction check (docs/config.md)."""

    mask_iou_min: float = field(default=0.75, metadata={"min": 0.0, "max": 1.0})
    pose_residual_max_px: float = field(default=2.0, metadata=_pos(0.0))
    stem_points_per_mm_min: float = field(default=3.0, metadata=_pos(0.0))  # 1 mm voxels: a 2.5 mm stem gives ~5
    block_tolerance_rel: float = field(default=0.02, metadata=_pos(0.0))
    # the stem density's window above the rim plane (5 mm slices): a species whose stem can
    # end lower (a millet culm: 10-60 mm above the rim) checks only where every stem is
    stem_density_from_mm: float = field(default=5.0, metadata={"min": 0.0, "max": 500.0})
    stem_density_to_mm: float = field(default=45.0, metadata={"min": 1.0, "max": 1000.0})

    def __post_init__(self) -> None:
        if self.stem_density_to_mm < self.stem_density_from_mm + 5.0:
            raise ValueError(f"qc.stem_density_to_mm: {self.stem_density_to_mm:g} must be at least one 5 mm slice "
                             f"above qc.stem_density_from_mm ({self.stem_density_from_mm:g})")


@dataclass(frozen=True)
class ReconstructConfig:
    """Reconstruction (docs/reconstruction.md, docs/config.md): masks and carving, poses
    (SfM), cleaning, quality check."""

    # the black box: a pixel (masks) or a cloud point (cleaning) with every channel in this
    # range is background; (12, 12, 12) is the box's noise, the seed's (40, 45, 50) lost the
    # shaded needles (docs/reconstruction.md)
    background_min_rgb: tuple[int, int, int] = field(default=(0, 0, 0), metadata={"min": 0, "max": 255})
    # (8, 8, 8): the box's noise never exceeds it (tuning seed 102: 1 of 10 M background pixels
    # reaches 8, none 9); partial needle tips at the leader then stay foreground
    background_max_rgb: tuple[int, int, int] = field(default=(8, 8, 8), metadata={"min": 0, "max": 255})
    # the platter: where a pixel's ray meets it (radius about the axis, top at y = 0), neutral
    # grey (chroma <= platter_max_chroma) up to the platter's grey + platter_tolerance is
    # background too; radius 0 turns the rule off
    platter_radius_mm: float = field(default=160.0, metadata={"min": 0.0, "max": 2000.0})
    platter_thickness_mm: float = field(default=15.0, metadata={"min": 0.0, "max": 500.0})
    platter_tolerance: int = field(default=8, metadata={"min": 0, "max": 255})  # above its grey (found per view)
    platter_max_chroma: int = field(default=6, metadata={"min": 0, "max": 255})
    voxel_mm: float = field(default=1.0, metadata={"min": 0.05, "max": 50.0})
    # the carving's finest test: 0.7 px around the voxel centre keeps the leader's needle
    # tips (tuning seed 102 with (8, 8, 8): height -2.2 % at 0.4 px, -0.7 % at 0.7 px)
    mask_tolerance_px: float = field(default=0.7, metadata={"min": 0.0, "max": 5.0})
    allowed_misses: int = field(default=1, metadata={"min": 0, "max": 10})
    # where the snapped surface sits relative to the mask's edge (px, + outwards)
    snap_tolerance_px: float = field(default=0.0, metadata={"min": -2.0, "max": 5.0})
    # the stem inside the needle crown from bark-coloured votes in the hull (reconstruct/bark.py)
    hidden_stem: bool = True
    # the stem between the soil and the rim, seen against the soil by the views that look
    # into the pot (reconstruct/below_rim.py; needs clean.drop_lid)
    stem_below_rim: bool = True
    # needle and leaf tips above the cloud's top, thinner than the carving's test, from a
    # relaxed carving grown upwards out of the hull (reconstruct/tips.py)
    thin_tips: bool = True
    # SfM: "auto" only when a camera has no turntable calibration, "check" also cross-checks
    # calibrated encoder poses (costs about a minute per 72 views), "never" refuses uncalibrated scans
    sfm: Literal["auto", "check", "never"] = "auto"
    sfm_neighbours: int = field(default=8, metadata={"min": 1, "max": 36})
    clean: CleanConfig = field(default_factory=CleanConfig)
    qc: QcConfig = field(default_factory=QcConfig)

    def __post_init__(self) -> None:
        for old, new in (("background_rgb_min", "background_min_rgb"), ("background_rgb_max", "background_max_rgb")):
            v = getattr(self.clean, old)
            if v is not None and tuple(v) != tuple(getattr(self, new)):
                raise ValueError(f"reconstruct.clean.{old} = {list(v)}: this key is gone, the cleaning uses "
                                 f"reconstruct.{new} (now {list(getattr(self, new))}); delete it or set {new}")

    @property
    def tolerance_px(self) -> float:  # the name station.reconstruct.dense.DenseParams uses
        return self.mask_tolerance_px


@dataclass(frozen=True)
class Profile:
    name: str
    species: Literal["massoniana", "millet"]
    scan: ScanConfig = field(default_factory=ScanConfig)
    settle: SettleConfig = field(default_factory=SettleConfig)
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    traits: TraitsConfig = field(default_factory=TraitsConfig)
    reconstruct: ReconstructConfig = field(default_factory=ReconstructConfig)
    calibration_max_age_days: float = field(default=90.0, metadata=_pos(0.0))
    description: str | None = None

    def __post_init__(self) -> None:
        if self.scan.shaper != "none" and self.settle.mode != "predictive":
            raise ValueError(f"scan.shaper: {self.scan.shaper} needs settle.mode: predictive (its fit of the "
                             f"first step identifies the sway to shape for), got settle.mode: {self.settle.mode}")


def _move_sim_keys(path: str | Path, node) -> None:
    """Move the old simulator keys of a station file's nodes into its `sim:` section (a
    warning for each names the file, line and new place); both places at once is an error."""
    import warnings

    import yaml

    keys = root_keys(path, node)
    st = keys.get("station")
    if not isinstance(st, yaml.MappingNode):
        return  # the loader reports it
    def key(n, name):
        return next(((k, v) for k, v in n.value if isinstance(k, yaml.ScalarNode) and k.value == name), None)
    moved: list[tuple[yaml.Node, str, str, list[str], yaml.Node]] = []  # (key, old, new, where, value)
    seed = key(st, "sim_seed")
    if seed is not None:
        moved.append((seed[0], "station.sim_seed", "station.sim.seed", ["seed"], seed[1]))
    cams = key(st, "cameras")
    if cams is not None and isinstance(cams[1], yaml.SequenceNode):
        for i, cam in enumerate(cams[1].value):
            if not isinstance(cam, yaml.MappingNode):
                continue
            nm = key(cam, "name")
            name = nm[1].value if nm is not None and isinstance(nm[1], yaml.ScalarNode) else str(i)
            for old, new in (("sim_distortion", "distortion"), ("sim_principal_offset_px", "principal_offset_px")):
                kv = key(cam, old)
                if kv is not None:
                    moved.append((kv[0], f"station.cameras[{i}].{old}", f"station.sim.cameras.{name}.{new}",
                                  ["cameras", name, new], kv[1]))
    if not moved:
        return
    drop = {id(k) for k, *_ in moved}
    for n in [st] + ([c for c in cams[1].value if isinstance(c, yaml.MappingNode)] if cams else []):
        n.value = [(k, v) for k, v in n.value if id(k) not in drop]
    sim = key(st, "sim")
    if sim is None:
        sim = (yaml.ScalarNode("tag:yaml.org,2002:str", "sim", moved[0][0].start_mark),
               yaml.MappingNode("tag:yaml.org,2002:map", [], moved[0][0].start_mark))
        st.value.append(sim)
    problems = []
    for kn, old, new, where, value in moved:
        at = sim[1]
        for part in where[:-1]:
            sub = key(at, part) if isinstance(at, yaml.MappingNode) else None
            if sub is None and isinstance(at, yaml.MappingNode):
                sub = (yaml.ScalarNode("tag:yaml.org,2002:str", part, kn.start_mark),
                       yaml.MappingNode("tag:yaml.org,2002:map", [], kn.start_mark))
                at.value.append(sub)
            at = sub[1] if sub is not None else None
        if not isinstance(at, yaml.MappingNode) or key(at, where[-1]) is not None:
            problems.append(f"{path}:{kn.start_mark.line + 1}: {old}: this key moved to {new}, "
                            f"which the file sets too; keep only {new}")
            continue
        at.value.append((yaml.ScalarNode("tag:yaml.org,2002:str", where[-1], kn.start_mark), value))
        warnings.warn(f"{path}:{kn.start_mark.line + 1}: {old}: simulator-only key, moved to {new} "
                      f"(docs/config.md); the file still loads", ConfigDeprecationWarning, stacklevel=4)
    if problems:
        raise ConfigError(problems)


def _load_station_node(path: str | Path, node) -> StationConfig:
    if node is not None:
        _move_sim_keys(path, node)
    return load_node(path, node, StationConfig, root_key="station")


def load_station(path: str | Path) -> StationConfig:
    return _load_station_node(path, compose_file(path))


def load_profile(path: str | Path) -> Profile:
    return load_yaml(path, Profile, root_key="profile")


def load_any(path: str | Path) -> StationConfig | Profile:
    """Load a station file or a profile, told apart by its top-level key (parsed once)."""
    node = compose_file(path)
    keys = root_keys(path, node)
    if "profile" in keys:
        return load_node(path, node, Profile, root_key="profile")
    if "station" in keys:
        return _load_station_node(path, node)
    got = ", ".join(repr(k)[:40] for k in sorted(keys)[:5])
    raise ConfigError([f"{path}:{node.start_mark.line + 1}: expected a top-level key 'station' or "
                       f"'profile', got {got}"])
