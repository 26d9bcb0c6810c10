"""A real mocap frame posed in front of the camera, for the solver and energy tests."""
from __future__ import annotations

import numpy as np

from common import config
from common.body import BodyModel
from common.motion import load_motion
from common.sim.rig import SyntheticRig
from common.skeleton import local_to_params
from common.tracker.energy import PoseModel

HIPS_Z_M = 2.7   # the hips this far from the camera


def posed_truth(clip: str, t: float = 1.5) -> tuple[SyntheticRig, PoseModel, np.ndarray]:
    """The rig of ``clip`` (under the data folder's mocap/) on the tracker mesh, its pose
    model, and the truth params at BVH time ``t`` with the hips HIPS_Z_M from the camera."""
    motion = load_motion(config.data_dir() / "mocap" / clip)
    rig = SyntheticRig(motion, BodyModel.load("tracker"), seed=0, bvh_start=t - 0.5,
                       bvh_end=t + 0.5, t0=0.0)
    truth = local_to_params(*rig.pose_cam(np.array([t])), rig.body.actor)[0]
    pose = PoseModel(rig.body)
    truth[2] += HIPS_Z_M - pose.joints(truth)[0][0, 2]
    return rig, pose, truth
