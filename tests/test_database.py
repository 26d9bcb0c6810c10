"""Pose database: build on a few clips, .npz round trip and errors, retargeting, surface kernel."""
import argparse
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common import quat
from common.body import BodyModel
from common.config import data_dir
from common.kernels.surface import visible_centroids, visible_centroids_reference
from common.motion import load_motion
from common.sensors import BONE_AXIS, virtual_sensors
from common.skeleton import PARENTS, fk_reference, params_to_local
from common.tracker.database import (FORMAT_VERSION, HOLDOUT, BuildSettings, DatabaseError,
                                     PoseDatabase, clip_files, hip_height)
from common.tracker.features import BodySurface, heading_of, tip_vertices
from services import db as db_service

CLIPS = ["07_01", "14_37"]  # a walk (MB rig) and a standing drink (Daz rig): short, both rigs


@pytest.fixture(scope="module")
def body():
    return BodyModel.load("tracker")


@pytest.fixture(scope="module")
def small_db(body):
    return PoseDatabase.build(progress=False, clips=CLIPS, body=body)


@pytest.fixture(scope="module")
def actor():
    return load_motion(clip_files(data_dir())["13_09"]).skeleton


@pytest.fixture(scope="module")
def adb(small_db, actor, body):
    return small_db.for_actor(actor, body)


@pytest.fixture()
def tiny_data(tmp_path):
    """A data folder holding two short clips (links) and the real body folder."""
    real = data_dir()
    files = clip_files(real)
    for name in CLIPS:
        src = files[name]
        dst = tmp_path / "mocap" / src.relative_to(real / "mocap")
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.symlink_to(src)
    (tmp_path / "body").symlink_to(real / "body")
    return tmp_path


def test_holdout_clips_exist_and_build_leaves_them_out(tiny_data):
    files = clip_files(data_dir())
    assert 8 <= len(HOLDOUT) <= 10 and set(HOLDOUT) <= set(files)
    assert all(reason for reason in HOLDOUT.values())
    # A holdout clip in the data folder is not used by a default build.
    src = files["13_09"]
    dst = tiny_data / "mocap" / src.relative_to(data_dir() / "mocap")
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.symlink_to(src)
    db = PoseDatabase.build(tiny_data, progress=False)
    assert db.clip_names == tuple(sorted(CLIPS))


def test_poses_are_normalised_and_thinned(small_db):
    p = small_db.params
    assert np.all(p[:, [0, 2, 3]] == 0.0)
    assert np.all(p[:, 1] > 0.5)  # root height kept (standing poses)
    assert small_db.meta["sampled"] > len(small_db)  # near duplicates were dropped
    radius = small_db.meta["settings"]["dedup_m"]
    for c in range(len(CLIPS)):
        x = small_db.positions[small_db.clip == c].reshape(-1, 69)
        cheb = np.abs(x[:, None] - x[None]).max(-1)
        np.fill_diagonal(cheb, np.inf)
        assert cheb.min() > radius
    # Frames are BVH frames of 60 Hz sampling: even numbers after frame 1.
    assert np.all((small_db.frame - 1) % 2 == 0)


def test_root_height_is_scaled_to_the_reference_leg(small_db, body):
    motion = load_motion(clip_files(data_dir())["07_01"])
    first = small_db.params[(small_db.clip == 0) & (small_db.frame == motion.frames[0])]
    ratio = hip_height(small_db.reference) / hip_height(motion.skeleton)
    np.testing.assert_allclose(first[0, 1], motion.root_pos[0, 1] * ratio, rtol=1e-9)


def test_npz_round_trip(small_db, tmp_path):
    path = small_db.save(tmp_path / "db.npz")
    back = PoseDatabase.load(path)
    for key in ("params", "positions", "optical", "inertial", "centre_offset", "clip", "frame"):
        np.testing.assert_array_equal(getattr(back, key), getattr(small_db, key))
    np.testing.assert_array_equal(back.reference.offsets, small_db.reference.offsets)
    assert back.clip_names == small_db.clip_names and back.meta == small_db.meta


def test_other_version_is_refused(small_db, tmp_path):
    path = small_db.save(tmp_path / "db.npz")
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays["version"] = np.array(FORMAT_VERSION + 1)
    np.savez(path, **arrays)
    with pytest.raises(DatabaseError, match="version"):
        PoseDatabase.load(path)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "missing_key", "not_there"])
def test_damaged_file_raises_database_error(small_db, tmp_path, damage):
    path = small_db.save(tmp_path / "db.npz")
    if damage == "garbage":
        path.write_bytes(b"this is no npz file")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:5000])
    elif damage == "missing_key":
        with np.load(path) as npz:
            arrays = {k: npz[k] for k in npz.files if k != "inertial"}
        np.savez(path, **arrays)
    else:
        path.unlink()
    with pytest.raises(DatabaseError):
        PoseDatabase.load(path)


def test_load_or_build_caches_and_rebuilds_when_stale(tiny_data, tmp_path):
    path = tmp_path / "cache" / "posedb.npz"
    first = PoseDatabase.load_or_build(path, data=tiny_data, progress=False)
    assert path.is_file() and first.clip_names == tuple(sorted(CLIPS))
    stamp = path.stat().st_mtime_ns
    PoseDatabase.load_or_build(path, data=tiny_data, progress=False)
    assert path.stat().st_mtime_ns == stamp  # loaded, not rebuilt
    other = PoseDatabase.load_or_build(path, data=tiny_data, progress=False,
                                       settings=BuildSettings(rate_hz=30.0, dedup_m=0.0))
    assert len(other) != len(first) and path.stat().st_mtime_ns != stamp
    path.write_bytes(b"broken")
    assert len(PoseDatabase.load_or_build(path, data=tiny_data, progress=False)) == len(first)


def test_cli_build(tiny_data, tmp_path, capsys):
    out = tmp_path / "cli.npz"
    rc = db_service.main(argparse.Namespace(db_command="build", output=str(out), data=str(tiny_data)))
    assert rc == 0 and "poses" in capsys.readouterr().out
    assert len(PoseDatabase.load(out)) > 0


def test_for_actor_equals_fresh_fk(small_db, adb, actor):
    params = small_db.params.copy()
    params[:, 1] *= hip_height(actor) / hip_height(small_db.reference)
    np.testing.assert_allclose(adb.params, params)
    root, local = params_to_local(params)
    pos, rot = fk_reference(PARENTS, actor.offsets, root, local)
    np.testing.assert_allclose(adb.positions, pos, atol=1e-9)
    assert np.linalg.norm(adb.positions - small_db.positions, axis=-1).max() > 0.02  # really retargeted
    assert len(adb.optical_tree.data) == len(adb) == len(small_db)


def test_inertial_feature_against_scipy(small_db, adb, actor):
    _, rot = fk_reference(PARENTS, actor.offsets, *params_to_local(adb.params))
    readings = virtual_sensors(rot)
    r = Rotation.from_quat(readings[..., [1, 2, 3, 0]].reshape(-1, 4)).as_matrix().reshape(-1, 6, 3, 3)
    want = np.concatenate([np.einsum("nab,nbc,c->na", r[:, 0].transpose(0, 2, 1), r[:, b], BONE_AXIS[b])
                           for b in range(1, 6)], axis=1)
    np.testing.assert_allclose(adb.inertial, want, atol=1e-9)
    np.testing.assert_allclose(small_db.inertial, want, atol=1e-9)  # skeleton-independent


def test_optical_feature_against_full_skinning(body, adb, actor):
    fitted = body.fit(actor)
    surface = BodySurface.of(fitted)
    rows = np.linspace(0, len(adb) - 1, 5).astype(int)
    root, local = params_to_local(adb.params[rows])
    pos, rot = fk_reference(PARENTS, actor.offsets, root, local)
    tips = np.stack([fitted.skin(root[i], local[i])[tip_vertices(body)] for i in range(len(rows))])
    centre = surface.centre(pos, rot)
    want = (tips - centre[:, None]).reshape(len(rows), 15)
    np.testing.assert_allclose(adb.optical[rows], want, atol=1e-9)
    np.testing.assert_allclose(adb.centre_offset[rows], centre - pos[:, 0], atol=1e-12)
    # The head tip is the top of the head; the visible centroid lies in front of the Hips.
    assert np.all(tips[:, 0, 1] > pos[:, 6, 1] + 0.1)
    assert np.all(adb.centre_offset[rows, 2] > 0.02)


def test_visible_centroid_kernel_against_reference(body, actor):
    surface = BodySurface.of(body.fit(actor))
    rng = np.random.default_rng(3)
    motion = load_motion(clip_files(data_dir())["13_09"])
    pos, rot = motion.fk(rng.choice(motion.n_frames, 6, replace=False))
    towards = np.array([0.6, 0.0, 0.8])
    right = np.cross([0.0, 1.0, 0.0], towards)
    up = np.cross(towards, right)
    args = (pos, rot, surface.joint, surface.local, surface.normal, surface.area, towards, right, up,
            0.05, 0.06, 40)
    out = np.empty((len(pos), 3))
    visible_centroids(*args, out)
    np.testing.assert_allclose(out, visible_centroids_reference(*args), atol=1e-12)
    # Hidden-surface removal matters: without it (tol huge) the centroid moves.
    loose = visible_centroids_reference(*args[:-2], 1e3, 40)
    assert np.linalg.norm(loose - out, axis=1).max() > 0.005


def test_bad_actor_is_refused(small_db, body):
    class Bad:
        offsets = np.zeros((3, 3))
    with pytest.raises(DatabaseError, match="offsets"):
        small_db.for_actor(Bad(), body)


def test_heading_of_a_turned_database_pose(adb):
    q = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), 2.0)
    _, local = params_to_local(adb.params[:3])
    assert np.allclose(heading_of(local[:, 0]), 0.0, atol=1e-12)
    assert np.allclose(heading_of(quat.mul(q, local[:, 0])), 2.0, atol=1e-9)


def test_subset_and_concat_rejoin_the_same_poses(small_db, body):
    walk = small_db.clip_names.index("07_01")
    parts = [small_db.subset(small_db.clip == walk), small_db.subset(small_db.clip != walk)]
    # ``other`` lists its clips in the reverse order: concat maps them by name.
    other = PoseDatabase.build(progress=False, clips=list(reversed(CLIPS)), body=body)
    joined = PoseDatabase.concat([*parts, other])
    assert len(joined) == 2 * len(small_db) and joined.clip_names == small_db.clip_names
    names = np.array(joined.clip_names)[joined.clip]
    want = np.concatenate([np.array(p.clip_names)[p.clip] for p in (*parts, other)])
    np.testing.assert_array_equal(names, want)
    for key in ("params", "optical", "inertial", "frame"):
        np.testing.assert_array_equal(getattr(joined, key)[:len(small_db)],
                                      np.concatenate([getattr(p, key) for p in parts]))
    # A joined database is a database: it round-trips and retargets.
    assert len(joined.for_actor(small_db.reference, body)) == len(joined)


def test_subset_and_concat_refuse_what_does_not_fit(small_db):
    with pytest.raises(DatabaseError, match="bool mask"):
        small_db.subset(np.ones(len(small_db) + 1, bool))
    with pytest.raises(DatabaseError, match="nothing"):
        PoseDatabase.concat([])
    other = dataclasses.replace(small_db, reference=dataclasses.replace(
        small_db.reference, offsets=small_db.reference.offsets * 1.1))
    with pytest.raises(DatabaseError, match="reference skeletons"):
        PoseDatabase.concat([small_db, other])
