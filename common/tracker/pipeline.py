"""The hybrid tracker per depth frame (DESIGN §8).

Stages: 1 segmentation, 2 geodesic extrema, 3 global orientation from the
root IMU, 4 optical / inertial database lookup and their selection, 5
visibility model in X^DB, 6 two local optimisations (from X^DB and X^last),
7 late fusion.  What a variant switches on or off is a record of
:mod:`common.tracker.variants` (hdb, the paper's method; hdbi, hdbr and
dense beyond it, dense with stage 6 of :mod:`common.tracker.dense`; odb, idb,
depth, imu for the paper's comparison); :meth:`Tracker.process` runs the
stages in order and reads that record.

Initialisation (t0): the camera↔IMU heading is unknown until the person faces
the camera.  Until then every IMU variant tracks as ``depth`` does, with the
state "init"; the first frame whose torso plane faces the camera fixes the
alignment (common.tracker.orientation) from the pose tracked there.

Every tracked frame returns a :class:`FrameTrace` of what each stage decided,
so evaluations and the service read results instead of reaching into stages.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from common import quat
from common.body import FittedBody
from common.camera import Intrinsics
from common.sensors import IMU_BONE_INDEX, IMU_NAMES, MOUNTS
from common.skeleton import N_PARAMS
from common.tracker import arm_search, lookup
from common.tracker.database import ActorDatabase
from common.tracker.dense import DenseImage, DenseParams, DenseSolver, ThreadedSolver
from common.tracker.drift import SENSOR_PARTS, DriftParams, HeadingCorrection
from common.tracker.energy import Observation, bone_axes, observe, orientation_targets
from common.tracker.features import SENSOR_ROWS, heading_of, heading_quat
from common.tracker.fusion import FusionResult, arm_starts, fuse, fuse_dense
from common.tracker.geodesic import N_EPS, Extrema, geodesic_extrema
from common.tracker.imu_sync import ImuSample
from common.tracker.mounting import MountEstimate
from common.tracker.optimize import Solver, SolverParams
from common.tracker.orientation import (HeadingStandIn, RootOrientation, faces_camera,
                                         torso_front)
from common.tracker.rendered_index import RenderedIndex
from common.tracker.segmentation import Segmentation, Segmenter
from common.tracker.variants import Variant, variant as variant_named
from common.tracker.visibility import Visibility, VisibilityModel

_ALL_PARAMS = np.arange(N_PARAMS, dtype=np.int32)
_ROOT_IMU = IMU_NAMES.index("root")
_STAND_IN_ROWS = np.array([IMU_NAMES.index(n) for n in HeadingStandIn.SENSORS])
# With the root sensor and the stand-in's three silent, t0 aligns on the first of these.
T0_FOREARMS = ("larm", "rarm")


@dataclass(frozen=True)
class TrackerSettings:
    n_extrema: int = 50
    tau1: float = lookup.TAU1
    tau2: float = lookup.TAU2
    tau3: float = 0.1
    min_points: int = 300            # fewer person pixels: nobody there
    frontal_deg: float = 20.0        # torso normal this close to the optical axis = facing the camera
    fixed_correspondences: int = 50  # the depth variant's fixed C_X
    # hdbi: λ of the orientation term (m of Eq. 3 per unit squared chord of an axis: 20°
    # off = 0.12·λ), the sensors whose bone directions it compares, and those of them
    # whose whole orientation it compares (not the forearms: the elbow is a hinge, so
    # the model could follow a forearm's twist only by turning the upper arm).
    orient_weight: float = 0.25
    orient_sensors: tuple[str, ...] = ("larm", "rarm", "lleg", "rleg", "head")
    orient_whole: tuple[str, ...] = ("lleg", "rleg", "head")
    solver: SolverParams = field(default_factory=SolverParams)
    dense: DenseParams = field(default_factory=DenseParams)   # the dense variant's stage 6
    # The dense stage's starts solved at once on this many threads (the kernel releases
    # the GIL; 1: one after another).  The poses are the same either way; a second
    # thread costs 7-10 % CPU and competes with the background calibration, so it is for
    # hosts with cores to spare (docs/tracker_stages.md, "Threads").
    threads: int = 1
    # Whether the IMUs sit on known mounts (the nominal ones, or an estimate's).  A
    # calibration's template tracker does not know them yet, and before t0 nothing
    # (no orientation term) weighs against the wrong inertial hit of a sensor strapped
    # on at an unknown angle, so it makes no inertial start before t0; and its model's
    # bones are the template's, not the person's, so its orientation term compares the
    # sensors' nominal axes rather than the bones' (energy.bone_axes).
    mounts_known: bool = True
    # IMU heading drift corrected from the depth fit after t0 (None: off, the default;
    # common.tracker.drift says when it pays).
    drift: DriftParams | None = None


@dataclass(frozen=True)
class FrameTrace:
    """What each stage decided in one frame; None where a stage did not run."""
    n_points: int = 0                        # 1: the person's pixels
    segmentation: Segmentation | None = None  # 1: the person as segmented
    extrema: Extrema | None = None           # 2: geodesic extrema of the observed person
    heading: float | None = None             # 3: root heading ψ (rad) the lookups used
    aligned: bool = False                    # 3: the IMUs were aligned (t0 done) here
    lookup: lookup.LookupResult | None = None  # 4: both hits, which one, ε(t), Δ(t)
    x_db: np.ndarray | None = None           # 4-5: X^DB placed in the camera (42,)
    x_s_db: np.ndarray | None = None         # 4-5: X_S^DB, the inertial hit placed alike
    visibility: Visibility | None = None     # 5: with the correspondences actually used
    observation: Observation | None = None   # 6: the observed points and extrema
    fusion: FusionResult | None = None       # 6-7: both solves, their energies, the winner
    timings_ms: dict = field(default_factory=dict)  # stage -> ms

    @property
    def which(self) -> str | None:
        """The start late fusion took: "db" (X^DB), "last" (X^last), "inertial" (X_S^DB)."""
        return None if self.fusion is None else self.fusion.which


@dataclass
class TrackResult:
    params: np.ndarray
    positions: np.ndarray   # (J, 3) camera space
    rotations: np.ndarray   # (J, 4) global, camera space
    state: str              # "init" | "tracking" | "imu_only" | "lost"
    lookup: str             # "optical" | "inertial" | "none"
    visibility: dict
    energy: float | None
    trace: FrameTrace
    imu_missing: tuple[str, ...] = ()   # IMUs whose readings the frame was tracked without

    @property
    def timings_ms(self) -> dict:
        return self.trace.timings_ms


class Tracker:
    """One person seen by one camera.  Build it with
    :func:`common.tracker.factory.tracker_factory`, which loads the body model and the
    actor's database once; ``lookup`` replaces the variant's stage 4 (e.g. an oracle)."""

    def __init__(self, fitted: FittedBody, intr: Intrinsics, adb: ActorDatabase,
                 variant: str | Variant = "hdb", settings: TrackerSettings = TrackerSettings(),
                 optical_index: RenderedIndex | None = None,
                 lookup_stage: lookup.LookupStage | None = None):
        self.variant = variant if isinstance(variant, Variant) else variant_named(variant)
        unknown = (set(settings.orient_sensors) | set(settings.orient_whole)) - set(IMU_NAMES)
        if unknown:
            raise ValueError(f"unknown orientation sensors {sorted(unknown)}, expected {IMU_NAMES}")
        self.settings = settings
        self.adb = adb
        self.vis_model = VisibilityModel(fitted, intr, tau3=settings.tau3)
        self.model = self.vis_model.pose
        self.solver = Solver(self.model, settings.solver)
        if self.variant.generative == "dense":
            self.dense_solver = DenseSolver(self.model, intr, settings.dense)
            self.dense_starts = ThreadedSolver(self.dense_solver, settings.threads) \
                if settings.threads > 1 else self.dense_solver
            self.dense_image = DenseImage(intr, settings.dense)
        self.segmenter = Segmenter(intr)
        self.orientation = RootOrientation()
        self.stand_in = HeadingStandIn()
        self.drift = HeadingCorrection(settings.drift) if settings.drift is not None else None
        self._drift_t: float | None = None   # the IMU time of the last drift update
        self.lookup = lookup_stage or lookup.LookupStage(
            adb, self.variant, settings.tau1, settings.tau2,
            optical_index.tree if optical_index is not None else None)
        self.fixed_vertices = _spread_vertices(fitted, settings.fixed_correspondences)
        self.last: np.ndarray | None = None
        self.before: np.ndarray | None = None   # the pose before the last (the dense prior)
        self.mounts: MountEstimate | None = None  # how the IMUs are strapped on, once known
        self._orient_weights = settings.orient_weight * np.array(
            [n in settings.orient_sensors for n in IMU_NAMES], dtype=np.float64)
        self._orient_whole = np.array([n in settings.orient_whole for n in IMU_NAMES])
        self._axes, self._axes_of = None, None
        # The root sets the Hips whole; the rest as the IMU term holds them.
        self._drift_whole = self._orient_whole | (np.array(IMU_NAMES) == "root")

    def _joint_positions(self, params: np.ndarray) -> np.ndarray:
        return self.model.joints(params)[0]

    def _joint_rotations(self, params: np.ndarray) -> np.ndarray:
        return self.model.joints(params)[1]

    def _forearms(self, imu: ImuSample) -> np.ndarray:
        """(2, 4) the forearm bones' camera-space rotations the IMUs read (NaN: none)."""
        rows = [IMU_NAMES.index("larm"), IMU_NAMES.index("rarm")]
        sensors = self.orientation.sensors_in_camera(imu.quat)[rows]
        out = quat.mul(sensors, quat.conj(MOUNTS[rows]))
        out[~imu.ok[rows]] = np.nan
        return out

    def _bone_axes(self) -> np.ndarray | None:
        # The actor's bones, where the sensors are read in the model's bone frames:
        # on known mounts, or through the mounts estimated on this model.
        if not (self.settings.mounts_known or self.mounts is not None):
            return None
        fitted = self.model.fitted
        if self._axes_of is not fitted:
            self._axes, self._axes_of = bone_axes(fitted.actor.offsets), fitted
        return self._axes

    @property
    def uses_imu(self) -> bool:
        return self.variant.imu

    def reset(self) -> None:
        """Re-initialise (t0 again): forget the alignment, the drift and the last pose."""
        self.orientation.reset()
        self.stand_in.reset()
        if self.drift is not None:
            self.drift.reset()
        self._drift_t = None
        self.last = self.before = None

    def adopt(self, other: "Tracker") -> None:
        """Carry on from ``other`` (the same camera, another actor: the actor calibration's
        switch): its room model, IMU alignment, drift offsets and last poses."""
        self.segmenter = other.segmenter
        self.orientation = other.orientation
        self.stand_in = other.stand_in
        if self.drift is not None and other.drift is not None:
            self.drift = other.drift
        self._drift_t = other._drift_t
        self.last, self.before = other.last, other.before
        self.mounts = other.mounts

    def use_mounts(self, mounts: MountEstimate) -> None:
        """Read every IMU through its estimated mount from now on, aligned by the
        estimate's A (common.tracker.mounting)."""
        self.mounts = mounts
        self.orientation.align(mounts.alignment)

    # ------------------------------------------------------------------ per frame
    def process(self, depth: np.ndarray, scale: float, imu: ImuSample | None) -> TrackResult:
        result = self._process(depth, scale, imu)
        result.imu_missing = _missing(imu) if self.variant.imu else ()
        return result

    def _process(self, depth: np.ndarray, scale: float, imu: ImuSample | None) -> TrackResult:
        clock = _Clock()
        var = self.variant
        imu = self._mounted(imu)
        full = var.imu and imu is not None and bool(imu.ok.all())
        if self.drift is not None and imu is not None and self.orientation.calibrated:
            imu = ImuSample(imu.t, self.drift.apply(imu.quat), imu.ok)
        sample, imu = imu, self._readings(imu)
        aligned = imu is not None and self.orientation.calibrated
        present = None if full else imu.ok if imu is not None else None
        looked_up = imu.quat if aligned or (full and var.inertial_before_t0 and (
            self.settings.mounts_known or self.mounts is not None)) else None
        if aligned and not var.depth_after_t0:
            return self._inertial_only(imu, clock)
        # 1 segmentation
        seg = self.segmenter.segment(depth, scale)
        clock.lap("segment")
        if seg.n < self.settings.min_points:
            return self._lost(FrameTrace(seg.n, timings_ms=clock.laps_ms()))
        # 2 geodesic extrema: the sparse energy's n_extrema, the lookup's first five else
        # (each extremum depends only on those before it, so the five are the same), none
        # when neither reads them
        sparse = var.generative == "sparse"
        n_ext = self.settings.n_extrema if sparse else N_EPS
        ext = geodesic_extrema(seg.mask, seg.points, n_extrema=n_ext) \
            if sparse or self.lookup.reads_extrema(aligned) else None
        obs = observe(seg.points, ext.points, n_extrema=n_ext) if sparse else None
        clock.lap("extrema")
        # 3 global orientation: the root IMU after t0, the torso plane before
        if aligned:
            hips = self.orientation.hips_rotation(imu.quat[0])
            heading = float(heading_of(hips))
            if sample.ok[_ROOT_IMU]:   # ready for the root sensor going silent
                self.stand_in.learn(heading, self._bone_headings(imu))
        else:
            front, _ = torso_front(seg.points, seg.centroid)
            hips = None
            heading = math.atan2(front[0], front[2])
        clock.lap("orientation")
        # 4 database lookups and Eq. 8
        found = self.lookup(ext, seg.centroid, heading, looked_up, present, aligned)
        trace = FrameTrace(seg.n, seg, ext, heading, aligned, found)
        if found.kind == "none":  # too few extrema and no IMU: nothing to look up
            return self._lost(dataclasses.replace(trace, timings_ms=clock.laps_ms()))
        x_db = lookup.pose_in_camera(self.adb, found.chosen.index, heading, seg.centroid)
        x_s = lookup.pose_in_camera(self.adb, found.inertial.index, heading, seg.centroid) \
            if found.inertial is not None else x_db
        if hips is not None:
            x_db[3:6] = x_s[3:6] = _root_angles(hips)
        clock.lap("lookup")
        # 5 visibility model in X^DB
        v = self.vis_model.evaluate(x_db, sparse=sparse)
        x_db[0:3] += _centroid_shift(seg.centroid, v.depth_centroid)
        if var.fixed_correspondences or not aligned:
            # Baak et al.: fixed correspondences, every parameter active.
            v = dataclasses.replace(v, model_vertices=self.fixed_vertices, active=_ALL_PARAMS)
        clock.lap("visibility")
        # 6-7 two local optimisations and late fusion
        weights = self._orient_weights if present is None else self._orient_weights * present
        orient = orientation_targets(self.orientation.sensors_in_camera(imu.quat), weights,
                                     self._orient_whole, self._bone_axes()) \
            if var.orientation_term and aligned else None
        fused = None
        seen = len(v.active) if var.generative == "dense" else len(v.surface)
        if not seen:
            # X^DB is seen nowhere (outside the image, or every part below τ3): nothing
            # to align the model with; the pose is the lookup's, as late fusion gives
            # it for an empty X_act.
            final, energy = x_s.copy(), None
        elif var.generative == "dense":
            whole = self.segmenter.with_attached(seg)
            image = self.dense_image.observe(whole.mask, whole.points, whole.pixels, depth,
                                             scale)
            d = self.settings.dense
            arms = arm_starts(self.last, x_db, self._joint_positions, d.arm_gate) \
                if d.arm_starts != "off" and aligned and self.last is not None else None
            # The cone needs the forearm's direction in the model's bone frame.
            if arms is not None and d.arm_search and self._bone_axes() is not None:
                arms.update(arm_search.propose(self.last, self._forearms(imu),
                                               self._joint_positions, self._joint_rotations,
                                               self.model.fitted.actor.offsets, image.z,
                                               whole.mask, self.dense_image.intr))
            fused = fuse_dense(x_db, self.last, x_s, image, v.active, self.dense_starts, orient,
                               self.dense_solver.predict(self.last, self.before),
                               inertial_start=not aligned and found.inertial is not None
                               and found.kind == "optical", extra=arms,
                               screen=d.screen_iter if d.arm_starts == "screened" else None)
            final, energy = fused.params, fused.energy
        else:
            fused = fuse(x_db, self.last, x_s, obs, v, self.solver, orient)
            final, energy = fused.params, fused.energy
        clock.lap("optimize")
        if var.imu and sample is not None and not self.orientation.calibrated:
            self._maybe_calibrate(front, final, sample)
        elif aligned and fused is not None and self.drift is not None:
            self._update_drift(imu, sample.ok, final, v.part_visibility)
        if aligned and not sample.ok[_ROOT_IMU]:
            self._learn_stand_in(seg, final, sample)
        # "init" only until t0; after it, a frame without IMU readings is tracked on depth.
        state = "init" if var.imu and not self.orientation.calibrated else "tracking"
        vis = {} if var.fixed_correspondences else v.part_visibility
        trace = dataclasses.replace(trace, x_db=x_db, x_s_db=x_s, visibility=v,
                                    observation=obs, fusion=fused)
        return self._finish(final, state, found.kind, vis, energy, trace, clock)

    # ------------------------------------------------------------------ without a depth fit
    def held(self) -> TrackResult:
        """The last pose (the rest pose before any), as a "lost" frame reports it."""
        return self._lost(FrameTrace())

    def imu_only(self, imu: ImuSample | None) -> TrackResult | None:
        """A pose from the IMUs alone, as the ``imu`` variant tracks after t0 (state
        "imu_only"): None without IMUs in this variant, t0, a last pose, or usable
        readings.  It does not become the last pose: the depth fit resumes from its own."""
        readings = self._readings(self._mounted(imu))
        if readings is None or not self.orientation.calibrated or self.last is None:
            return None
        params = self.inertial_params(readings)
        pos, rot = self.model.joints(params)
        return TrackResult(params, pos, quat.canonical(rot), "imu_only", "inertial", {}, None,
                           FrameTrace(aligned=True), _missing(imu))

    def inertial_params(self, imu: ImuSample) -> np.ndarray:
        """A pose from the IMUs alone (needs t0 and a last pose): the inertial lookup's
        pose, the root rotation from the root IMU, the root position where the last
        pose had it (without depth nothing else tells it)."""
        hips = self.orientation.hips_rotation(imu.quat[0])
        hit = lookup.inertial_lookup(self.adb, imu.quat, None if imu.ok.all() else imu.ok)
        params = self.adb.params[hit.index].copy()
        params[3:6] = _root_angles(hips)
        params[0:3] = self.last[0:3]
        return params

    # ------------------------------------------------------------------ helpers
    def _mounted(self, imu: ImuSample | None) -> ImuSample | None:
        """The readings as sensors on their nominal mounts would give them, once the
        mounts are estimated."""
        if self.mounts is None or imu is None:
            return imu
        return ImuSample(imu.t, self.mounts.correct(imu.quat), imu.ok)

    def _readings(self, imu: ImuSample | None) -> ImuSample | None:
        """The readings this frame can use: all six; or, once t0 aligned them, those
        that are there when some are missing (a sensor gone silent), with a missing root
        reading replaced by the one the last pose's Hips imply (every other reading is
        looked up relative to it).  None without IMUs, or with nothing to use: before
        t0 (which aligns on a full set), or with no reading besides the root's."""
        if not self.variant.imu or imu is None:
            return None
        if bool(imu.ok.all()):
            return imu
        if not self.orientation.calibrated or not imu.ok[SENSOR_ROWS].any():
            return None
        if imu.ok[_ROOT_IMU]:
            return imu
        if self.last is None:
            return None
        _, rot = self.model.joints(self.last)
        hips = rot[0]   # joint 0: the Hips
        psi = self.stand_in.heading(self._bone_headings(imu))
        if psi is not None:   # the last pose's Hips turned to the other sensors' heading
            hips = quat.mul(heading_quat(psi - float(heading_of(hips))), hips)
        readings = imu.quat.copy()
        readings[_ROOT_IMU] = self.orientation.root_reading(hips)
        ok = imu.ok.copy()
        ok[_ROOT_IMU] = True
        return ImuSample(imu.t, readings, ok)

    def _bone_headings(self, imu: ImuSample) -> dict[str, float]:
        """Headings of the stand-in sensors' bones (camera space) by their readings."""
        rows = _STAND_IN_ROWS[imu.ok[_STAND_IN_ROWS]]
        if not len(rows):
            return {}
        # One batched product per frame: per-sensor numpy calls cost ~0.35 ms.
        bones = quat.mul(self.orientation.sensors_in_camera(imu.quat[rows]),
                         quat.conj(MOUNTS[rows]))
        return {IMU_NAMES[k]: float(psi) for k, psi in zip(rows, heading_of(bones))}

    def _learn_stand_in(self, seg, params: np.ndarray, imu: ImuSample) -> None:
        """With the root silent: a frame whose torso plane faces the camera (or away:
        the plane cannot tell) teaches the stand-in the sensors' offsets to the
        fitted Hips."""
        front, _ = torso_front(seg.points, seg.centroid)
        if math.degrees(math.acos(min(1.0, -front[2]))) > self.settings.frontal_deg:
            return
        _, rot = self.model.joints(params)
        self.stand_in.learn(float(heading_of(rot[0])), self._bone_headings(imu))

    def _inertial_only(self, imu: ImuSample, clock) -> TrackResult:
        """The imu variant after t0 (score it root-relative)."""
        params = self.inertial_params(imu)
        clock.lap("lookup")
        return self._finish(params, "tracking", "inertial", {}, None, FrameTrace(aligned=True),
                            clock)

    def _maybe_calibrate(self, front: np.ndarray, params: np.ndarray, imu: ImuSample) -> None:
        """t0: the first frames whose torso faces the camera (``front``: this frame's
        torso-plane front direction) fix the IMU alignment, from the root sensor.  With
        the root silent, from the lower legs and the head that report, taken to face
        where the fitted Hips do in these frontal standing frames (the fit's own heading
        of a head or an upright shin, a twist depth barely shows, is not sound); with
        none of them, from the first of T0_FOREARMS through its own fitted bone."""
        if math.degrees(math.acos(min(1.0, -front[2]))) > self.settings.frontal_deg:
            return
        _, rot = self.model.joints(params)
        if not faces_camera(rot[0]):   # a fit flipped front to back: not a t0 frame
            return
        up = self.segmenter.up()
        if imu.ok[_ROOT_IMU]:
            self.orientation.offer(rot[0], imu.quat[_ROOT_IMU], up, "root")
            return
        rows = _STAND_IN_ROWS[imu.ok[_STAND_IN_ROWS]]
        if len(rows):
            self.orientation.offer(np.repeat(rot[:1], len(rows), axis=0), imu.quat[rows], up,
                                   tuple(IMU_NAMES[k] for k in rows))
            return
        sensor = next((n for n in T0_FOREARMS if imu.ok[IMU_NAMES.index(n)]), None)
        if sensor is not None:
            k = IMU_NAMES.index(sensor)
            self.orientation.offer(rot[IMU_BONE_INDEX[k]], imu.quat[k], up, sensor)

    def _update_drift(self, imu: ImuSample, measured: np.ndarray, params: np.ndarray,
                      part_visibility: dict) -> None:
        """The fitted pose against the (corrected) readings: each sensor that measured
        (``measured``: not a root reading implied by the last pose) and whose body
        part the fit sees moves its heading offset (common.tracker.drift)."""
        dt = 0.0 if self._drift_t is None else imu.t - self._drift_t
        self._drift_t = imu.t
        least = self.drift.params.min_visibility
        seen = measured & np.array([part_visibility.get(SENSOR_PARTS[n], 0.0) >= least
                                  for n in IMU_NAMES])
        _, rot = self.model.joints(params)
        self.drift.update(imu.quat, rot[IMU_BONE_INDEX], self.orientation.alignment, seen,
                          self._drift_whole, dt)

    def _finish(self, params, state, kind, vis, energy, trace, clock) -> TrackResult:
        self.before, self.last = self.last, params
        pos, rot = self.model.joints(params)
        clock.lap("fusion")
        return TrackResult(params, pos, quat.canonical(rot), state, kind, vis,
                           None if energy is None else float(energy),
                           dataclasses.replace(trace, timings_ms=clock.laps_ms()))

    def _lost(self, trace: FrameTrace) -> TrackResult:
        params = self.last if self.last is not None else np.zeros(N_PARAMS)
        pos, rot = self.model.joints(params)
        return TrackResult(params, pos, quat.canonical(rot), "lost", "none", {}, None, trace)


def _missing(imu: ImuSample | None) -> tuple[str, ...]:
    """Names of the IMUs without a reading in ``imu`` (all of them without a sample)."""
    return IMU_NAMES if imu is None else tuple(n for n, ok in zip(IMU_NAMES, imu.ok) if not ok)


def _centroid_shift(centroid: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Translation putting ``seen``, the centroid of X^DB's virtual depth points, on
    the cloud's ``centroid`` (zero when nothing was rendered).

    The lookup places X^DB by the database's centre offset: the centroid of the
    surface a camera sees of the pose from the front.  A person turned sideways
    or away shows the camera another surface, and that misplaces X^DB by up to
    ~10 cm in depth.  The visibility model has just rendered the surface the
    camera sees of X^DB, so both centroids are measured alike (docs/benchmark.md:
    hdb 67 -> 48 mm on d6_turns, 82 -> 61 mm on d6_circle).
    """
    return centroid - seen if np.isfinite(seen).all() else np.zeros(3)


def _root_angles(hips_rot: np.ndarray) -> np.ndarray:
    """Root rotation parameters (Euler "YZX") of a Hips rotation."""
    return quat.to_euler(hips_rot, "YZX")


def _spread_vertices(fitted: FittedBody, n: int) -> np.ndarray:
    """n vertices spread over the front of the body (farthest-point sampling, rest pose).

    The depth variant's fixed correspondences C_X, as Baak et al. fix them once.
    """
    verts = fitted.model.verts
    front = np.flatnonzero(verts[:, 2] > np.median(verts[:, 2]))
    chosen = [front[np.argmax(verts[front, 1])]]
    dist = np.linalg.norm(verts[front] - verts[chosen[0]], axis=1)
    for _ in range(n - 1):
        k = int(np.argmax(dist))
        chosen.append(front[k])
        dist = np.minimum(dist, np.linalg.norm(verts[front] - verts[front[k]], axis=1))
    return np.asarray(chosen, dtype=np.int32)


class _Clock:
    def __init__(self):
        self.laps: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + now - self._t
        self._t = now

    def laps_ms(self) -> dict[str, float]:
        return {k: s * 1e3 for k, s in self.laps.items()}
