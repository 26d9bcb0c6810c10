"""Body shapes: MakeHuman's macro rule, targets applied to the mesh, synth --body."""
from __future__ import annotations

import gzip

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from common import config
from common.body import PARTS, BodyError, BodyModel, load_arrays, load_shaped_render
from common.body_mesh import _read_obj, shaped_render
from common.body_shape import (AVERAGE, PRESETS, TARGET_DIR, BodyShape, ShapeError, parse_shape,
                               read_target, shape_offsets, shape_targets)
from common.sim import synthesis
from common.skeleton import INDEX
from common.wire.recording import RecordingReader
from services.cli import main as cli_main

# Every modifier off its knots, so all 16 universal and 16 proportions corners weigh in.
ODD = BodyShape(gender=0.3, age=0.7, muscle=0.2, weight=0.8, proportions=0.1)


@pytest.fixture(scope="module")
def body_dir():
    return config.data_dir() / "body"


def _makehuman_weight(name: str, shape: BodyShape) -> float:
    """MakeHuman's human.py rule written out: a target's weight from its file name."""
    g, a, m, w, p = shape.gender, shape.age, shape.muscle, shape.weight, shape.proportions
    vals = {"female": 1 - g, "male": g, "young": 2 - 2 * a, "old": 2 * a - 1,
            "minmuscle": max(0, 1 - 2 * m), "maxmuscle": max(0, 2 * m - 1),
            "minweight": max(0, 1 - 2 * w), "maxweight": max(0, 2 * w - 1),
            "uncommonproportions": max(0, 1 - 2 * p), "idealproportions": max(0, 2 * p - 1)}
    vals["averagemuscle"] = 1 - vals["minmuscle"] - vals["maxmuscle"]
    vals["averageweight"] = 1 - vals["minweight"] - vals["maxweight"]
    stem = name.split("/")[-1].removesuffix(".target.gz").removeprefix("universal-")
    return float(np.prod([vals[c] for c in stem.split("-")]))


def _all_targets(body_dir):
    root = body_dir / TARGET_DIR
    return sorted(p.relative_to(body_dir).as_posix()
                  for p in [*root.glob("universal-*.target.gz"),
                            *root.glob("proportions/*.target.gz")])


@pytest.mark.parametrize("shape", [AVERAGE, ODD, *PRESETS.values(),
                                   BodyShape(gender=1, age=1, muscle=1, weight=0, proportions=0)])
def test_target_weights_follow_makehuman_rule(body_dir, shape):
    got = shape_targets(body_dir, shape)
    want = {n: _makehuman_weight(n, shape) for n in _all_targets(body_dir)}
    assert set(got) == {n for n, v in want.items() if v != 0}
    for name, v in got.items():
        assert v == pytest.approx(want[name], abs=1e-12), name
    universal = sum(v for n, v in want.items() if "universal-" in n)
    proportions = sum(v for n, v in want.items() if "proportions/" in n)
    assert universal == pytest.approx(1.0)  # the corners' weights split the whole body
    assert proportions == pytest.approx(abs(2 * shape.proportions - 1))  # 0.5 is "regular": none


def _slow_read(path):
    """One target file, line by line."""
    rows = {}
    with gzip.open(path, "rt") as fh:
        for line in fh:
            if line.startswith("#") or not line.strip():
                continue
            i, dx, dy, dz = line.split()
            rows[int(i)] = rows.get(int(i), np.zeros(3)) + [float(dx), float(dy), float(dz)]
    return rows


def test_read_target_equals_line_by_line(body_dir):
    path = body_dir / TARGET_DIR / "universal-male-young-maxmuscle-maxweight.target.gz"
    idx, delta = read_target(path)
    slow = _slow_read(path)
    assert sorted(idx.tolist()) == sorted(slow) and len(idx) > 1000
    for i, d in zip(idx, delta):
        assert np.array_equal(d, slow[int(i)])


def test_shaped_render_mesh_equals_slow_reference(body_dir):
    slow = np.zeros((19158, 3))
    for name in _all_targets(body_dir):
        weight = _makehuman_weight(name, ODD)
        for i, d in (_slow_read(body_dir / name).items() if weight else ()):
            slow[i] += weight * d
    np.testing.assert_allclose(shape_offsets(body_dir, ODD), slow, rtol=0, atol=1e-12)
    _, faces = _read_obj(body_dir / "legacy_default.obj")
    used = np.unique(np.concatenate(faces))
    avg, odd = BodyModel.load("render"), BodyModel.load("render", shape=ODD)
    # Decimetres to metres; the asset's axes are the tracker's (docs/body_model.md).
    np.testing.assert_allclose(odd.verts - avg.verts, 0.1 * slow[used], rtol=0, atol=1e-12)
    assert np.abs(odd.joints - avg.joints).max() > 1e-3  # joints follow the mesh
    assert np.array_equal(odd.tris, avg.tris) and np.array_equal(odd.w_idx, avg.w_idx)


def test_zero_offsets_give_the_average_mesh_exactly(body_dir):
    a = load_arrays()
    zero = shaped_render(body_dir, np.zeros((19158, 3)))
    assert np.array_equal(zero["render_verts"], a["render_verts"])
    assert np.array_equal(zero["joints"], a["joints"])


def test_shaped_mesh_is_cached_by_shape(tmp_path):
    first = load_shaped_render(PRESETS["slim"], cache=tmp_path)
    assert len(list(tmp_path.glob("body-shape-*.npz"))) == 1
    again = load_shaped_render(PRESETS["slim"], cache=tmp_path)
    assert np.array_equal(first["render_verts"], again["render_verts"])
    load_shaped_render(PRESETS["heavy"], cache=tmp_path)
    assert len(list(tmp_path.glob("body-shape-*.npz"))) == 2


def _girth(model: BodyModel, actor, *joints: str) -> float:
    """Circumference (convex hull) of the torso's cross-section at the joints' mean height,
    the mesh fitted to actor."""
    fitted = model.fit(actor)
    verts = fitted.skin(*fitted.bind_pose())
    y = fitted.fk(*fitted.bind_pose())[0][[INDEX[j] for j in joints], 1].mean()
    sel = (model.part_of == PARTS.index("body")) & (np.abs(verts[:, 1] - y) < 0.01)
    return ConvexHull(verts[sel][:, [0, 2]]).area


def test_heavy_is_wider_and_slim_narrower_at_the_same_skeleton():
    avg = BodyModel.load("render")
    actor = avg.mesh_skeleton()
    waist = {n: _girth(BodyModel.load("render", shape=PRESETS[n]), actor, "LowerBack", "Spine")
             for n in ("slim", "average", "heavy")}
    assert waist["heavy"] > 1.25 * waist["average"]
    assert waist["slim"] < 0.95 * waist["average"]
    muscular = BodyModel.load("render", shape=PRESETS["muscular"])
    assert _girth(muscular, actor, "Spine1") > 1.04 * _girth(avg, actor, "Spine1")  # chest
    # Girth changes, the actor's size does not: the fitted body keeps its height.
    def height(model):
        fitted = model.fit(actor)
        y = fitted.skin(*fitted.bind_pose())[:, 1]
        return y.max() - y.min()
    for name in ("slim", "heavy", "female", "male"):
        assert height(BodyModel.load("render", shape=PRESETS[name])) == pytest.approx(
            height(avg), abs=0.02), name


def test_parse_shape():
    assert parse_shape("average") == AVERAGE
    assert parse_shape("heavy") == PRESETS["heavy"] and PRESETS["heavy"].preset == "heavy"
    assert parse_shape("weight=0.8, muscle=0") == BodyShape(weight=0.8, muscle=0.0)
    assert parse_shape("female,weight=1") == BodyShape(gender=0, proportions=1, weight=1)
    assert parse_shape("weight=0.8").to_meta() == {
        "preset": None, "gender": 0.5, "age": 0.5, "muscle": 0.5, "weight": 0.8,
        "proportions": 0.5}
    for text, message in (("fat", "unknown body preset 'fat'"),
                          ("height=1", "unknown body key 'height'"),
                          ("weight=1.5", "outside 0-1"), ("weight=nan", "outside 0-1"),
                          ("weight=heavy", "not a number"), ("age=0.2", "adult ages"),
                          ("weight=1,weight=0", "given twice"), ("", "empty"),
                          ("weight=1,slim", "expected k=v")):
        with pytest.raises(ShapeError, match=message):
            parse_shape(text)


def test_tracker_mesh_takes_no_shape():
    with pytest.raises(BodyError, match="only the render mesh"):
        BodyModel.load("tracker", shape=PRESETS["heavy"])


def test_cli_rejects_bad_body_text_with_one_line(tmp_path, capsys):
    for text in ("weight=2", "tall", "height=0.5"):
        assert cli_main(["synth", "cmu_mb/05/05_02.bvh.gz", "-o", str(tmp_path / "x.rec"),
                         "--body", text]) == 2
        err = capsys.readouterr().err
        assert err.startswith("fusepose synth: --body") and err.count("\n") == 1, err
    assert not (tmp_path / "x.rec").exists()


def _records(path, stream=""):
    return [(key, t, payload) for key, t, payload in RecordingReader(path)
            if key.startswith(f"fusepose/{stream}")]


def test_average_body_is_todays_recording_bit_for_bit(tmp_path, monkeypatch):
    monkeypatch.setattr(synthesis.time, "time", lambda: 1.8e9)  # the recordings' t0
    clip = config.data_dir() / "mocap" / "cmu_mb/05/05_02.bvh.gz"
    runs = {}
    for name, kw in (("today", {}), ("average", {"shape": parse_shape("average")}),
                     ("heavy", {"shape": parse_shape("heavy")})):
        runs[name] = tmp_path / f"{name}.rec"
        synthesis.synthesize(clip, runs[name], data=config.data_dir(), seed=5, start=2.0,
                             seconds=0.2, show_progress=False, **kw)
    today, average, heavy = (_records(runs[n], "depth/") for n in ("today", "average", "heavy"))
    assert len(today) == 7 and today == average
    assert heavy != today
    assert _records(runs["today"]) == _records(runs["average"])  # imu and truth too
    assert RecordingReader(runs["today"]).meta["body_shape"] == AVERAGE.to_meta()
    assert RecordingReader(runs["heavy"]).meta["body_shape"]["preset"] == "heavy"
