"""Actor calibration: the person's skeleton and girth from the first seconds of depth.

The tracker starts on a template actor (the default clip's skeleton with the
mocap subjects' mean proportions, :data:`TEMPLATE_RATIOS`) and the average
body mesh.  While it tracks, :class:`CalibrationWindow` keeps a few frames
spread over the first ``seconds`` in which every body part is seen, each with
the pose tracked there.  :func:`calibrate` then searches ten ratios to the
template (:data:`RATIOS`: overall height, upper arm, forearm, thigh, shank,
shoulder and hip width, spine, neck and head, each left and right alike, and
the girth of ``BodyModel.fit``).  A trial's score: every frame's pose
re-fitted on the trial's body (the dense stage's solver), that body rendered,
and the :func:`discrepancy` of the rendering from the observed person, averaged
over the frames, plus a prior from the subjects' spread of each ratio
(:data:`PRIOR_SPREAD`).  A longer arm pokes out of the silhouette, a shorter
one leaves the pixels of its hand unexplained.  The IMUs say nothing of a
bone's length, so their term is off here.

The search is a compass search (each ratio in turn up and down by a step,
kept when the score falls, the step halved each round): the re-fits and the
pixel counts make the score piecewise constant at the scale of finite
differences.  The frames' poses re-fitted on the estimate, with the IMU
readings of the same frames, then give each sensor's mounting rotation
(common.tracker.mounting).  See docs/tracker_stages.md, "Actor calibration".
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from common.body import BodyError, BodyModel
from common.camera import Intrinsics
from common.render import new_result, render_into
from common.sensors import IMU_BONE_INDEX
from common.skeleton import INDEX, N_PARAMS, PARENTS, Skeleton, fk_reference
from common.tracker.dense import DenseImage, DenseParams, DenseSolver
from common.tracker.energy import PoseModel
from common.tracker.mounting import MountEstimate, estimate_mounts
from common.tracker.segmentation import Segmentation

RATIOS = ("height", "upper_arm", "forearm", "thigh", "shank", "shoulders", "hips", "spine",
          "neck", "girth")
_ALL = (0, 1, 2)
# Each length ratio: the joints whose rest offsets it scales, and along which axes
# (the widths only across the body: the hips' drop and the clavicles' rise stay).
SCALED = {
    "upper_arm": (("LeftForeArm", "RightForeArm"), _ALL),
    "forearm": (("LeftHand", "RightHand"), _ALL),
    "thigh": (("LeftLeg", "RightLeg"), _ALL),
    "shank": (("LeftFoot", "RightFoot"), _ALL),
    "shoulders": (("LeftShoulder", "RightShoulder", "LeftArm", "RightArm"), (0,)),
    "hips": (("LeftUpLeg", "RightUpLeg"), (0,)),
    "spine": (("LowerBack", "Spine", "Spine1"), _ALL),
    "neck": (("Neck", "Neck1", "Head"), _ALL),
}
# From the mocap data (bench/derive_proportions.py): the cmu_mb subjects' geometric
# mean of each ratio to the default clip's skeleton (the template the calibration
# starts from), and the standard deviation of its logarithm (the prior's spread).
TEMPLATE_RATIOS = (1.009, 0.951, 1.298, 1.068, 0.95, 0.956, 0.99, 0.978, 0.982, 1.0)
PRIOR_SPREAD = (0.03, 0.039, 0.111, 0.034, 0.03, 0.043, 0.101, 0.054, 0.044, 0.15)
_SPREAD = np.array(PRIOR_SPREAD)
# The whole body's size and girth first: they change every silhouette, so a limb's
# ratio searched before them would take up their misfit.
_SEARCH_ORDER = (0, len(RATIOS) - 1, *range(1, len(RATIOS) - 1))
_ALL_PARAMS = np.arange(N_PARAMS, dtype=np.int32)
# The bones between evaluation joints: what a skeleton's proportions are scored on
# (the rest offsets in between depend on a rig's conventions, these do not).
BONES = (("Hips", "Spine"), ("Spine", "Spine1"), ("Spine1", "Head"),
         ("Spine1", "LeftArm"), ("LeftArm", "LeftForeArm"), ("LeftForeArm", "LeftHand"),
         ("Spine1", "RightArm"), ("RightArm", "RightForeArm"), ("RightForeArm", "RightHand"),
         ("Hips", "LeftUpLeg"), ("LeftUpLeg", "LeftLeg"), ("LeftLeg", "LeftFoot"),
         ("Hips", "RightUpLeg"), ("RightUpLeg", "RightLeg"), ("RightLeg", "RightFoot"))
# The limbs' bones (upper and lower arms and legs): anatomical joints at both ends, so
# their lengths mean the same on every rig; the others end at trunk joints whose
# place inside the body is a rig's convention (docs/tracker_stages.md).
LIMB_BONES = tuple(k for k, (a, b) in enumerate(BONES)
                   if b in ("LeftForeArm", "LeftHand", "RightForeArm", "RightHand",
                            "LeftLeg", "LeftFoot", "RightLeg", "RightFoot"))


class CalibrationError(ValueError):
    """Calibration settings or input it cannot use."""


@dataclass(frozen=True)
class CalibrationParams:
    seconds: float = 5.0          # of data the estimate is made from (from the first frame)
    n_frames: int = 12            # frames kept, spread over ``seconds``
    min_frames: int = 4           # fewer usable frames after ``seconds``: keep collecting
    give_up_s: float = 30.0       # ... until this; then the template stays
    min_visibility: float = 0.3   # every body part at least this much seen in a kept frame
    steps: tuple[float, ...] = (0.16, 0.08, 0.04, 0.02)   # ratio steps, one round each
    max_moves: int = 3            # moves along one ratio in one round
    bounds: tuple[float, float] = (0.6, 1.8)        # of every ratio
    n_iter: int = 3               # LM iterations of each frame's re-fit per trial
    depth_tau: float = 0.03       # m: a depth misfit beyond this costs a pixel in full
                                  #   (the sensor's noise at 3-4 m plus the mesh's misfit)
    # The prior on the ratios (to the template): prior_weight/2 × Σ (ln r / PRIOR_SPREAD)².
    # A ratio two standard deviations of the mocap subjects off the template must
    # explain 0.2 % of the person's pixels in every frame; a split the data cannot see
    # (the elbow along a straight arm) then stays the template's.
    prior_weight: float = 0.001
    # The re-fits' dense settings: the tracker's, with the data term reaching 7 cm beside
    # a sample (the tracker's 4 cm holds a body that fits): a trial body's limbs start
    # farther from the person's, and the search was designed and measured with a window
    # of that width (docs/benchmark.md, "Actor calibration").
    dense: DenseParams = field(default_factory=lambda: DenseParams(data_reach=0.07))

    def __post_init__(self):
        bad = [n for n in ("seconds", "give_up_s") if not (math.isfinite(getattr(self, n))
                                                            and getattr(self, n) > 0)]
        bad += [n for n in ("n_frames", "min_frames", "max_moves", "n_iter")
                if not (isinstance(getattr(self, n), int) and getattr(self, n) >= 1)]
        if not (self.steps and all(0 < s < 0.5 for s in self.steps)):
            bad.append("steps in (0, 0.5)")
        lo, hi = self.bounds
        if not 0.5 <= lo < 1.0 < hi <= 2.0:
            bad.append("bounds around 1 within 0.5-2")
        if self.min_frames > self.n_frames or self.give_up_s < self.seconds:
            bad.append("min_frames <= n_frames and give_up_s >= seconds")
        if bad:
            raise CalibrationError(f"bad calibration settings: {', '.join(bad)}")


def actor_from_ratios(template: Skeleton, ratios: np.ndarray) -> Skeleton:
    """The template's skeleton with its proportions scaled by ``ratios`` (RATIOS order;
    the girth does not touch the skeleton)."""
    r = np.asarray(ratios, dtype=np.float64)
    offsets = np.array(template.offsets, dtype=np.float64) * r[0]
    for k, name in enumerate(RATIOS[1:-1], start=1):
        joints, axes = SCALED[name]
        for j in joints:
            offsets[INDEX[j], list(axes)] *= r[k]
    return Skeleton(offsets=offsets)


def bone_lengths(actor: Skeleton) -> np.ndarray:
    """Lengths (m) of :data:`BONES` in the actor's T-pose."""
    local = np.zeros((1, len(actor.offsets), 4))
    local[..., 0] = 1.0
    pos, _ = fk_reference(PARENTS, np.asarray(actor.offsets, np.float64), np.zeros((1, 3)), local)
    return np.array([np.linalg.norm(pos[0, INDEX[a]] - pos[0, INDEX[b]]) for a, b in BONES])


@dataclass(frozen=True)
class CalibrationFrame:
    """One kept frame: the person (as the dense stage reads it) and the pose tracked there."""
    t: float
    mask: np.ndarray
    points: np.ndarray
    pixels: np.ndarray
    depth: np.ndarray
    scale: float
    params: np.ndarray
    imu: np.ndarray | None = None      # (6, 4) the raw IMU readings at t (IMU_NAMES order)
    imu_ok: np.ndarray | None = None   # (6,) which of them were there


class CalibrationWindow:
    """The frames a calibration is made from, offered one tracked frame at a time."""

    def __init__(self, params: CalibrationParams = CalibrationParams()):
        self.params = params
        self.frames: list[CalibrationFrame] = []
        self.t_first: float | None = None
        self.t_last: float | None = None

    def offer(self, t: float, seg: Segmentation | None, depth: np.ndarray, scale: float,
              params: np.ndarray | None, part_visibility: dict, imu=None) -> bool:
        """Keep this frame if it is due (spread over the window) and shows the whole body;
        returns whether it was kept.  ``imu``: the frame's raw readings (an
        ``ImuSample``), for the mounting estimate."""
        p = self.params
        if self.t_first is None:
            self.t_first = t
        self.t_last = t
        spacing = p.seconds / p.n_frames
        if seg is None or params is None or len(self.frames) >= p.n_frames:
            return False
        if self.frames and t - self.frames[-1].t < spacing:
            return False
        if not part_visibility or min(part_visibility.values()) < p.min_visibility:
            return False
        self.frames.append(CalibrationFrame(
            t, seg.mask.copy(), seg.points.copy(), seg.pixels.copy(),
            np.array(depth, copy=True), float(scale), np.array(params, np.float64),
            None if imu is None else np.array(imu.quat, np.float64),
            None if imu is None else np.array(imu.ok, bool)))
        return True

    @property
    def elapsed(self) -> float:
        return 0.0 if self.t_first is None else self.t_last - self.t_first

    @property
    def ready(self) -> bool:
        n = len(self.frames)
        return n >= self.params.n_frames or (n >= self.params.min_frames
                                             and self.elapsed >= self.params.seconds)

    @property
    def failed(self) -> bool:
        return not self.ready and self.elapsed >= self.params.give_up_s


@dataclass(frozen=True)
class CalibrationResult:
    actor: Skeleton
    girth: float
    ratios: dict            # RATIOS -> ratio to the template
    score_start: float      # mean discrepancy (and prior) over the frames, the template
    score: float            # ... the estimate
    frames: int
    data_s: float           # the span of data the frames came from
    trials: int             # scores evaluated by the search
    compute_s: float
    mounts: MountEstimate | None = None   # the IMUs' mounting rotations (None: no IMUs,
                                          #   or no floor to fix gravity's direction)

    def to_info(self) -> dict:
        info = {"actor_skeleton": self.actor.to_meta(), "girth": round(self.girth, 4),
                "ratios": {k: round(v, 4) for k, v in self.ratios.items()},
                "score_start": round(self.score_start, 5), "score": round(self.score, 5),
                "frames": self.frames, "data_s": round(self.data_s, 2), "trials": self.trials,
                "compute_s": round(self.compute_s, 2)}
        return info if self.mounts is None else {**info, **self.mounts.to_info()}


def discrepancy(mask: np.ndarray, z: np.ndarray, model_z: np.ndarray, tau: float) -> float:
    """How far a rendered model depth image (0 = empty) is from the observed person
    (``mask``, depth ``z`` in m): per pixel 1 where only one of them is, min(1, (Δz/τ)²)
    where both are; summed, per observed pixel.  Unlike the dense energy's means over
    rows, this does not favour a smaller model whose fewer rows all fit."""
    mod = model_z > 0
    both = mask & mod
    dz = (model_z[both] - z[both]) / tau
    cost = np.count_nonzero(mask ^ mod) + float(np.minimum(dz * dz, 1.0).sum())
    return cost / max(1, np.count_nonzero(mask))


class _Trials:
    """One set of ratios scored: every frame's pose re-fitted (dense solve) on the
    body they make, then the mean discrepancy of its rendering from the frames."""

    def __init__(self, frames, body: BodyModel, template: Skeleton, intr: Intrinsics,
                 params: CalibrationParams):
        self.frames, self.body, self.template, self.params = frames, body, template, params
        self.intr = intr
        self.model = PoseModel(body.fit(template))
        self.solver = DenseSolver(self.model, intr, params.dense)
        self.image = DenseImage(intr, params.dense)
        self.observed = [np.where(f.mask, f.depth * f.scale, 0.0) for f in frames]
        self.render = new_result(intr)
        self.verts = np.empty((self.model.n_vertices, 3))
        self.tris = np.ascontiguousarray(body.tris, dtype=np.int32)
        self.count = 0

    def __call__(self, ratios: np.ndarray, poses: list[np.ndarray]):
        self.count += 1
        try:
            fitted = self.body.fit(actor_from_ratios(self.template, ratios), girth=ratios[-1])
        except BodyError:
            return math.inf, poses
        self.model.refit(fitted)
        total, out = 0.0, []
        for f, z, x0 in zip(self.frames, self.observed, poses):
            image = self.image.observe(f.mask, f.points, f.pixels, f.depth, f.scale)
            x = self.solver.solve(x0, image, _ALL_PARAMS, n_iter=self.params.n_iter).params
            render_into(self.render, self.model.skin(x, self.verts), self.tris, self.intr)
            total += discrepancy(f.mask, z, self.render.depth, self.params.depth_tau)
            out.append(x)
        z = np.log(ratios) / _SPREAD
        return total / len(self.frames) + 0.5 * self.params.prior_weight * float(z @ z), out


def calibrate(frames: list[CalibrationFrame], body: BodyModel, template: Skeleton,
              intr: Intrinsics, params: CalibrationParams = CalibrationParams(),
              up: np.ndarray | None = None) -> CalibrationResult:
    """The actor whose fitted body best explains ``frames`` (module doc); with the
    frames' IMU readings and the floor's normal ``up`` (camera space), also the
    IMUs' mounting rotations, from the frames' poses re-fitted on that actor."""
    if not frames:
        raise CalibrationError("no frames to calibrate from")
    began = time.perf_counter()
    trial = _Trials(frames, body, template, intr, params)
    ratios = np.ones(len(RATIOS))
    # Two re-fits on the template first: the poses settle before ratios are compared.
    _, poses = trial(ratios, [f.params for f in frames])
    start, poses = trial(ratios, poses)
    ratios, score, poses = _compass_search(trial, ratios, start, poses, params)
    mounts = _mounts(frames, poses, trial.model, up)
    return CalibrationResult(
        actor=actor_from_ratios(template, ratios), girth=float(ratios[-1]),
        ratios=dict(zip(RATIOS, ratios.tolist())), score_start=float(start),
        score=float(score), frames=len(frames), data_s=frames[-1].t - frames[0].t,
        trials=trial.count, compute_s=time.perf_counter() - began, mounts=mounts)


def _mounts(frames, poses, model: PoseModel, up) -> MountEstimate | None:
    """The mounting estimate from the frames' readings and their re-fitted poses (the
    bones' rotations do not depend on the bone lengths, so any actor's model gives
    them)."""
    kept = [(f, x) for f, x in zip(frames, poses) if f.imu is not None]
    if up is None or not kept:
        return None
    bones = np.array([model.joints(x)[1][IMU_BONE_INDEX] for _, x in kept])
    return estimate_mounts(bones, np.array([f.imu for f, _ in kept]),
                           np.array([f.imu_ok for f, _ in kept]), up)


def _compass_search(trial: _Trials, ratios: np.ndarray, score: float, poses: list,
                    params: CalibrationParams) -> tuple[np.ndarray, float]:
    """Each ratio in turn (``_SEARCH_ORDER``) up, else down, by a step while the score
    falls (up to ``max_moves`` steps), for each step of ``params.steps``; the best
    ratios, their score and the frames' poses re-fitted on them."""
    lo, hi = params.bounds
    for step in params.steps:
        for k in _SEARCH_ORDER:
            for sign in (1.0, -1.0):
                moved = False
                for _ in range(params.max_moves):
                    cand = ratios.copy()
                    cand[k] = min(hi, max(lo, cand[k] * (1.0 + sign * step)))
                    if cand[k] == ratios[k]:
                        break
                    s, p = trial(cand, poses)
                    if not s < score:
                        break
                    ratios, score, poses, moved = cand, s, p, True
                if moved:
                    break   # it went up: no need to try down
    return ratios, score, poses
