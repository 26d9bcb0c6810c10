"""Kinect-v1-like depth sensor model: floor and back wall, shadow, noise.

``Scene.render`` gives the clean static background (a floor plane and a back
wall, by ray–plane intersection).  ``DepthSensorModel.apply`` puts a clean
person depth image in front of it (per-pixel minimum) and turns the clean
depth into what a structured-light camera reports: projector shadow, flying
pixels and dropout at edges and grazing angles, Gaussian disparity noise,
disparity quantisation, range limits, uint16 millimetres.  The models and
their defaults are described in docs/simulation.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.camera import KINECT_V1_RANGE, Intrinsics
from common.kernels import depth_noise
from common.sensors import MetaParams, SensorModelError, is_number, require

DEPTH_SCALE = 0.001  # metres per unit of the uint16 output
_NORMAL_TABLE = depth_noise.normal_table()


@dataclass(frozen=True)
class Scene(MetaParams):
    """Static background in camera space (camera level, +y up).

    The floor is the plane y = -camera_height; the back wall crosses the
    optical axis at z = wall_distance, its normal turned by wall_yaw_deg about
    the camera's y axis.  None leaves the floor or the wall out.
    """

    camera_height: float | None = 0.95
    wall_distance: float | None = 4.2
    wall_yaw_deg: float = 0.0

    def __post_init__(self):
        for name in ("camera_height", "wall_distance"):
            value = getattr(self, name)
            require(value is None or (is_number(value) and value > 0.0),
                    f"Scene.{name} must be a positive number or None, got {value!r}")
        require(is_number(self.wall_yaw_deg) and abs(self.wall_yaw_deg) < 80.0,
                f"Scene.wall_yaw_deg must be within ±80°, got {self.wall_yaw_deg!r}")

    def render(self, intr: Intrinsics) -> np.ndarray:
        """Background depth (H, W) float64 metres, 0 where no plane is hit."""
        v, u = np.mgrid[0:intr.height, 0:intr.width].astype(np.float64)
        rx = -(u - intr.cx) / intr.fx  # ray with unit z: its parameter is the depth
        ry = -(v - intr.cy) / intr.fy
        depth = np.full(rx.shape, np.inf)
        if self.camera_height is not None:
            below = ry < 0.0
            depth[below] = self.camera_height / -ry[below]
        if self.wall_distance is not None:
            yaw = math.radians(self.wall_yaw_deg)
            along = math.sin(yaw) * rx + math.cos(yaw)  # wall normal · ray
            hit = along > 0.0
            t = np.full(rx.shape, np.inf)
            t[hit] = self.wall_distance * math.cos(yaw) / along[hit]
            depth = np.minimum(depth, t)
        return np.where(np.isfinite(depth), depth, 0.0)


@dataclass(frozen=True)
class KinectParams(MetaParams):
    """Structured-light sensor parameters (Kinect v1 defaults).

    Disparity quantities are in pixels of the native 640-wide sensor, so they
    mean the same at any output resolution.
    """

    projector_x: float = -0.075     # m, projector position on the camera x axis (−: camera's right)
    native_width: int = 640         # sensor width that disparity steps refer to
    subpixel: int = 8               # disparity steps per native pixel
    disparity_sigma: float = 0.06   # native px, Gaussian disparity noise
    min_depth: float = KINECT_V1_RANGE[0]
    max_depth: float = KINECT_V1_RANGE[1]
    shadow: bool = True
    shadow_tol_px: float = 0.5      # native px of disparity a blocker must be nearer by
    edge_jump_px: float = 1.0       # native px of disparity that make a depth discontinuity
    edge_dropout: float = 0.2       # probability an edge pixel is lost
    flying_prob: float = 0.2        # probability a discontinuity pixel takes an in-between depth
    grazing_deg: float = 75.0       # incidence angle where grazing dropout starts
    grazing_dropout: float = 1.0    # dropout probability reached at 90° incidence

    def __post_init__(self):
        name = type(self).__name__
        require(is_number(self.projector_x) and 0.0 < abs(self.projector_x) <= 0.5,
                f"{name}.projector_x must be a nonzero offset of at most 0.5 m, got {self.projector_x!r}")
        for key in ("native_width", "subpixel"):
            value = getattr(self, key)
            require(isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value > 0,
                    f"{name}.{key} must be a positive integer, got {value!r}")
        for key in ("disparity_sigma", "shadow_tol_px"):
            value = getattr(self, key)
            require(is_number(value) and value >= 0.0, f"{name}.{key} must be >= 0, got {value!r}")
        require(is_number(self.edge_jump_px) and self.edge_jump_px > 0.0,
                f"{name}.edge_jump_px must be > 0, got {self.edge_jump_px!r}")
        require(is_number(self.min_depth) and is_number(self.max_depth)
                and 0.0 <= self.min_depth < self.max_depth <= 65.535,
                f"{name} needs 0 <= min_depth < max_depth <= 65.535 m, "
                f"got {self.min_depth!r}, {self.max_depth!r}")
        require(isinstance(self.shadow, bool), f"{name}.shadow must be true or false")
        for key in ("edge_dropout", "flying_prob", "grazing_dropout"):
            value = getattr(self, key)
            require(is_number(value) and 0.0 <= value <= 1.0,
                    f"{name}.{key} must be a probability in [0, 1], got {value!r}")
        require(self.edge_dropout + self.flying_prob <= 1.0,
                f"{name}: edge_dropout + flying_prob must not exceed 1")
        require(is_number(self.grazing_deg) and 0.0 <= self.grazing_deg < 90.0,
                f"{name}.grazing_deg must be in [0, 90), got {self.grazing_deg!r}")

    def native_disparity_scale(self, intr: Intrinsics) -> float:
        """baseline × native focal length: native disparity (px) = this / depth (m)."""
        return abs(self.projector_x) * intr.fx * self.native_width / intr.width

    def depth_step(self, z, intr: Intrinsics):
        """Depth quantisation step at depth z (m), about z² / (baseline · f_native · subpixel)."""
        return np.asarray(z, dtype=np.float64) ** 2 / (self.native_disparity_scale(intr) * self.subpixel)


class DepthSensorModel:
    """Clean depth -> what a Kinect v1 would report (uint16 mm, DEPTH_SCALE).

    Keeps scratch arrays between frames: use one model per thread.
    """

    def __init__(self, params: KinectParams | None = None, scene: Scene | None = None):
        self.params = params if params is not None else KinectParams()
        self.scene = scene if scene is not None else Scene()
        if not isinstance(self.params, KinectParams) or not isinstance(self.scene, Scene):
            raise SensorModelError("DepthSensorModel needs a KinectParams and a Scene")
        self._backgrounds: dict[Intrinsics, np.ndarray] = {}
        self._work: dict[Intrinsics, _Workspace] = {}

    def to_meta(self) -> dict:
        return {"sensor": self.params.to_meta(), "scene": self.scene.to_meta()}

    @classmethod
    def from_meta(cls, meta: dict) -> "DepthSensorModel":
        if not isinstance(meta, dict) or set(meta) != {"sensor", "scene"}:
            raise SensorModelError("depth model meta must be a map with 'sensor' and 'scene'")
        return cls(KinectParams.from_meta(meta["sensor"]), Scene.from_meta(meta["scene"]))

    def background(self, intr: Intrinsics) -> np.ndarray:
        """The scene's clean depth at these intrinsics (rendered once, then cached)."""
        if intr not in self._backgrounds:
            bg = self.scene.render(intr)
            bg.flags.writeable = False
            self._backgrounds[intr] = bg
        return self._backgrounds[intr]

    def apply(self, person_depth: np.ndarray, intr: Intrinsics,
              rng: np.random.Generator) -> np.ndarray:
        """Clean person depth (H, W) metres, 0 = none -> measured uint16 mm image."""
        person = _checked_depth(person_depth, intr, "person depth")
        _check_rng(rng)
        work = self._workspace(intr)
        depth_noise.nearest_surface(person, self.background(intr), work.clean)
        return self._measure(work.clean, intr, rng)

    def measure(self, clean_depth: np.ndarray, intr: Intrinsics,
                rng: np.random.Generator) -> np.ndarray:
        """Any clean depth image (H, W) metres, 0 = none -> measured uint16 mm image."""
        z = _checked_depth(clean_depth, intr, "clean depth")
        _check_rng(rng)
        return self._measure(z, intr, rng)

    def _workspace(self, intr: Intrinsics) -> "_Workspace":
        if intr not in self._work:
            self._work[intr] = _Workspace(intr.height, intr.width)
        return self._work[intr]

    def _measure(self, z: np.ndarray, intr: Intrinsics, rng: np.random.Generator) -> np.ndarray:
        p = self.params
        work = self._workspace(intr)
        native = p.native_width / intr.width        # native pixels per working pixel
        a_native = p.native_disparity_scale(intr)
        bits = rng.bit_generator.random_raw(z.size).reshape(z.shape)
        # floats throughout: meta read from JSON may hold ints, and each type compiles anew
        depth_noise.projector_shadow(z, float(intr.fx * p.projector_x) if p.shadow else 0.0,
                                     float(p.edge_jump_px / native), float(p.shadow_tol_px / native),
                                     work.shadow)
        depth_noise.edge_effects(
            z, work.shadow, bits, float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy),
            a_native, float(p.edge_jump_px), float(p.edge_dropout), float(p.flying_prob),
            math.radians(p.grazing_deg), float(p.grazing_dropout), work.disparity, work.lit)
        depth_noise.normals_from_bits(bits, _NORMAL_TABLE, work.noise)
        return depth_noise.measure_mm(work.lit, work.noise, a_native, float(p.disparity_sigma),
                                      float(p.subpixel), float(p.min_depth), float(p.max_depth))


class _Workspace:
    """Per-resolution scratch arrays, reused every frame: fresh large arrays
    would cost about a third of the frame time in page faults."""

    def __init__(self, h: int, w: int):
        self.clean = np.empty((h, w))
        self.shadow = np.empty((h, w), dtype=np.uint8)
        self.disparity = np.empty((h + 2, w + 2))
        self.lit = np.empty((h, w))
        self.noise = np.empty((h, w))


def _checked_depth(depth, intr: Intrinsics, what: str) -> np.ndarray:
    if not isinstance(intr, Intrinsics):
        raise SensorModelError(f"intrinsics must be an Intrinsics, got {type(intr).__name__}")
    d = np.asarray(depth)
    if d.shape != (intr.height, intr.width):
        raise SensorModelError(
            f"{what} has shape {d.shape}, the intrinsics want ({intr.height}, {intr.width})")
    if not np.issubdtype(d.dtype, np.floating):
        raise SensorModelError(f"{what} must be float metres, got dtype {d.dtype}")
    d = np.ascontiguousarray(d, dtype=np.float64)
    if not np.all((d >= 0.0) & (d < np.inf)):  # false for NaN too
        raise SensorModelError(f"{what} must be finite and >= 0 (0 = no surface)")
    return d


def _check_rng(rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise SensorModelError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
