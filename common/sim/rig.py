"""A synthetic sensor rig: a mocap clip, placed once in front of a simulated
Kinect, seen by the depth model and felt by six simulated IMUs.

The same rig feeds ``fusepose synth`` (offline, into a recording) and the
live synthetic gateways: it only turns frame numbers and host times into
messages.  Host time t maps to BVH time ``bvh_start + (t - t0)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import quat
from common.body import BodyModel, FittedBody
from common.camera import Intrinsics, kinect_v1
from common.motion import Motion
from common.render import new_result, render_into
from common.sim.depth_model import DEPTH_SCALE, DepthSensorModel, KinectParams, Scene
from common.sim.imu_model import ImuParams, ImuSensorModel
from common.sim.placement import Placement, place_clip
from common.skeleton import JOINTS, PARENTS
from common.wire import schema

# What a receiving process would see: capture -> arrival on the tracker host.
DEPTH_TRANSPORT_S = 0.004
IMU_TRANSPORT_S = 0.002
PLACEMENT_FPS = 10.0  # the placement search looks at the clip this often


@dataclass(frozen=True)
class RigSettings:
    fps: float = 30.0
    width: int = 320
    height: int = 240
    depth_sensor: str = "kinect0"
    imu_sensor: str = "body0"
    encoding: str = "u16+zlib"
    # Another camera than a Kinect's (its own width and height then; None: Kinect v1 at
    # width x height).
    intrinsics: Intrinsics | None = None

    def to_meta(self) -> dict:
        meta = dict(self.__dict__)
        meta["intrinsics"] = None if self.intrinsics is None else self.intrinsics.to_meta()
        return meta


class SyntheticRig:
    """Depth frames, IMU bundles and truth for one placed clip."""

    def __init__(self, motion: Motion, body: BodyModel, *, seed: int, bvh_start: float,
                 bvh_end: float, t0: float, settings: RigSettings = RigSettings(),
                 kinect: KinectParams | None = None, scene: Scene | None = None,
                 imu: ImuParams | None = None):
        self.motion = motion
        self.settings = settings
        self.seed = int(seed)
        self.bvh_start = float(bvh_start)
        self.bvh_end = float(bvh_end)
        self.t0 = float(t0)
        self.intr: Intrinsics = settings.intrinsics or kinect_v1(settings.width, settings.height)
        self.depth_model = DepthSensorModel(kinect, scene)
        depth_seq, imu_seq = np.random.SeedSequence(self.seed).spawn(2)
        self._depth_rng = np.random.default_rng(depth_seq)
        self.imu_model = ImuSensorModel(imu, np.random.default_rng(imu_seq), self.t0)
        self.body: FittedBody = body.fit(motion.skeleton)
        self.placement: Placement = self._place()
        self._q_place = self.placement.rotation
        self._render = new_result(self.intr)
        self._verts = np.empty_like(body.verts)
        self._imu_seq = 0

    # --- timing and poses -------------------------------------------------
    def bvh_time(self, t_host) -> np.ndarray:
        return self.bvh_start + (np.asarray(t_host, dtype=np.float64) - self.t0)

    def frame_time(self, k: int) -> float:
        """Host capture time of depth frame k."""
        return self.t0 + k / self.settings.fps

    def pose_cam(self, t_bvh) -> tuple[np.ndarray, np.ndarray]:
        """(root_pos (N, 3), local_rot (N, J, 4)) at BVH times, in camera space."""
        root, local = self.motion.sample(t_bvh)
        local = local.copy()
        local[:, 0] = quat.mul(self._q_place, local[:, 0])
        return self.placement.apply(root), local

    def global_rot_at(self, t_host: np.ndarray) -> np.ndarray:
        root, local = self.pose_cam(self.bvh_time(t_host))
        return self.body.fk(root, local)[1]

    def _place(self) -> Placement:
        times = np.arange(self.bvh_start, max(self.bvh_end, self.bvh_start) + 1e-9,
                          1.0 / PLACEMENT_FPS)
        pos, rot = self.body.fk(*self.motion.sample(times))
        kin = self.depth_model.params
        return place_clip(pos, rot[0, 0], self.intr, self.depth_model.scene.camera_height,
                          (kin.min_depth, kin.max_depth))

    # --- messages ---------------------------------------------------------
    def frame(self, k: int) -> tuple[schema.DepthFrame, schema.PoseMessage]:
        """Depth frame k and the truth at its capture time."""
        t = self.frame_time(k)
        root, local = self.pose_cam(self.bvh_time([t]))
        pos, rot = self.body.fk(root[0], local[0])
        verts = self.body.skin_fk(pos, rot, out=self._verts)
        render_into(self._render, verts, self.body.tris, self.intr)
        image = self.depth_model.apply(self._render.depth, self.intr, self._depth_rng)
        s = self.settings
        depth = schema.DepthFrame.from_image(
            image, sensor=s.depth_sensor, seq=k, t=t, fx=self.intr.fx, fy=self.intr.fy,
            cx=self.intr.cx, cy=self.intr.cy, scale=DEPTH_SCALE, encoding=s.encoding)
        truth = schema.PoseMessage(
            type="truth", source=s.depth_sensor, seq=k, t=t, t_pub=t, joints=JOINTS,
            parents=PARENTS, position=pos, rotation=quat.canonical(rot), state="tracking",
            lookup="none", in_view=self.in_view(verts))
        return depth, truth

    def in_view(self, verts: np.ndarray) -> float:
        """Share of mesh vertices inside the image and the camera's depth range."""
        kin = self.depth_model.params
        z = verts[:, 2]
        ok = (z > kin.min_depth) & (z < kin.max_depth)
        uv = self.intr.project(verts[ok])
        inside = ((uv[:, 0] >= -0.5) & (uv[:, 0] < self.intr.width - 0.5)
                  & (uv[:, 1] >= -0.5) & (uv[:, 1] < self.intr.height - 0.5))
        return float(inside.sum()) / len(verts)

    def imu_until(self, t_host: float) -> list[schema.ImuBundle]:
        """IMU bundles sampled before host time ``t_host`` and not returned yet."""
        r = self.imu_model.read_until(t_host, self.global_rot_at)
        out = []
        for i in range(len(r.t)):
            out.append(schema.ImuBundle(sensor=self.settings.imu_sensor, seq=self._imu_seq,
                                        t=float(r.t[i]), names=r.names, quat=r.quat[i],
                                        ok=r.ok[i].tolist()))
            self._imu_seq += 1
        return out

    def meta(self) -> dict:
        """What a recording header records about this rig (DESIGN §6)."""
        imu = self.imu_model
        return {
            "bvh_scale": self.motion.unit_scale,
            "bvh_start": self.bvh_start,
            "bvh_end": self.bvh_end,
            "fps": self.settings.fps,
            "seed": self.seed,
            "t0": self.t0,
            "camera_from_world": self.placement.camera_from_world.round(9).tolist(),
            "imu_heading_offset": imu.heading_offset,
            "intrinsics": self.intr.to_meta(),
            "rig": self.settings.to_meta(),
            "noise": {"depth": self.depth_model.to_meta(),
                      "imu": imu.params.to_meta(), "imu_realised": imu.realised_meta()},
            "actor": self.motion.skeleton.to_meta(),
            "body_shape": self.body.model.shape.to_meta(),
            "placement": {"frames_in_view": self.placement.frames_in_view,
                          "frames_checked": self.placement.frames_total,
                          "checked_fps": PLACEMENT_FPS},
        }
