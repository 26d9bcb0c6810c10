"""BVH reader: every real clip, malformed files, gzip/plain/CRLF, BVH forward kinematics."""
import csv
import gzip
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common import config
from common.bvh import BvhError, bvh_fk, end_site_positions, load_bvh, valid_frames

MOCAP = config.data_dir() / "mocap"
MB_CLIP = MOCAP / "cmu_mb" / "07" / "07_01.bvh.gz"
DAZ_CLIP = MOCAP / "cmu_daz" / "10" / "10_01.bvh.gz"

SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 4 Xrotation Yposition Zrotation Yrotation
    End Site
    {
        OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.01
1 2 3 0 0 0 0 0 0 0
1 2 3 10 20 30 40 1 50 60
0 0 0 0 0 0 0 0 0 0
"""


def write(tmp_path, text: str, name: str = "clip.bvh"):
    path = tmp_path / name
    path.write_bytes(text.encode("ascii"))
    return path


def test_every_clip_parses_and_matches_the_catalogue():
    """One pass over the whole data set (also the figure behind the parse-time claim)."""
    with open(MOCAP / "clips.csv", newline="") as f:
        catalogue = {row["file"]: row for row in csv.DictReader(f)}
    bad = []
    n_valid = 0
    for path in sorted(MOCAP.rglob("*.bvh.gz")):
        rel = path.relative_to(MOCAP).as_posix()
        try:
            clip = load_bvh(path)
        except BvhError as e:
            bad.append(f"{rel}: {e}")
            continue
        row = catalogue[rel]
        problems = [what for what, ok in [
            ("rig", clip.rig == row["naming"]),
            ("frames", clip.n_frames == int(row["frames"])),
            ("joints", len(clip.joint_names) == int(row["joints"])),
            ("channels", clip.frames.shape[1] == int(row["channels"])),
            ("frame time", abs(clip.frame_time - float(row["frame_time"])) < 1e-6),
        ] if not ok]
        if problems:
            bad.append(f"{rel}: differs from clips.csv in {', '.join(problems)}")
        n_valid += int(clip.valid.sum())
    assert not bad, "bad clips:\n" + "\n".join(bad)
    assert len(catalogue) == 137
    # README: 181,147 frames without the T-pose frames, minus the 5 blank rows of 07_12/09_10.
    assert n_valid == 181_147 - 5


def test_blank_frames_after_the_t_pose_are_invalid():
    for rel, bad in [("cmu_mb/07/07_12.bvh.gz", [0, 1]),
                     ("cmu_mb/09/09_10.bvh.gz", [0, 1, 2, 3, 4])]:
        clip = load_bvh(MOCAP / rel)
        assert np.flatnonzero(~clip.valid).tolist() == bad


def test_valid_frames_is_generic():
    frames = np.arange(40.0).reshape(5, 8)
    frames[3] = 0.0
    assert valid_frames(frames).tolist() == [False, True, True, False, True]


def test_small_file_channels_end_site_and_position_channels(tmp_path):
    clip = load_bvh(write(tmp_path, SMALL))
    assert clip.joint_names == ("Hips", "Chest")
    assert clip.parents.tolist() == [-1, 0]
    assert clip.channels[1] == ("Xrotation", "Yposition", "Zrotation", "Yrotation")
    assert clip.end_site_parents.tolist() == [1]
    assert clip.end_site_offsets.tolist() == [[0.0, 5.0, 0.0]]
    assert clip.rig == "generic" and clip.unit_scale == 1.0
    assert clip.frames.shape == (3, 10)
    assert clip.valid.tolist() == [False, True, False]
    pos, rot = bvh_fk(clip, [1])
    # Chest: position channel adds to the offset; rotation order X, Z, Y (first outermost).
    hips = Rotation.from_euler("ZYX", [10, 20, 30], degrees=True)
    chest = hips * Rotation.from_euler("XZY", [40, 50, 60], degrees=True)
    assert np.allclose(pos[0, 1], [1, 2, 3] + hips.apply([0, 11, 0]))
    assert np.allclose(rot[0, 1][[1, 2, 3, 0]] * np.sign(rot[0, 1][0]),
                       chest.as_quat() * np.sign(chest.as_quat()[3]))
    ends = end_site_positions(clip, rot, pos)
    assert np.allclose(ends[0, 0], pos[0, 1] + chest.apply([0, 5, 0]))


@pytest.mark.parametrize("edit, line, words", [
    (lambda t: t.replace("MOTION\n", ""), 21, "MOTION"),
    (lambda t: t.replace("1 2 3 10 20 30 40 1 50 60", "1 2 3 10 20 30 40 1 50"), 20, "9 values"),
    (lambda t: t.replace("40 1 50", "40 x1 50"), 20, "non-numeric"),
    (lambda t: t.replace("0 0 0 0 0 0 0 0 0 0\n", "0 0 0 0 nan 0 0 0 0 0\n"), 21, "non-finite"),
    (lambda t: t.replace("Zrotation Yrotation\n", "Zrotation Wrotation\n"), 9, "unknown channel"),
    (lambda t: t.replace("  }\n}\nMOTION", "}\nMOTION"), 15, "hierarchy ends early"),
    (lambda t: t.replace("  }\n}\nMOTION", "  }\n}\n}\nMOTION"), 16, "unbalanced"),
    (lambda t: t.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), 8, "number"),
    (lambda t: t.replace("Frames: 3", "Frames: 4"), 17, "header says 4 frames"),
    (lambda t: t.replace("Frame Time: 0.01", "Frame Time: -1"), 18, "frame time"),
])
def test_malformed_files_name_the_line(tmp_path, edit, line, words):
    text = edit(SMALL)
    assert text != SMALL
    path = write(tmp_path, text)
    with pytest.raises(BvhError) as info:
        load_bvh(path)
    err = info.value
    assert err.line == line, str(err)
    assert words in err.message
    assert str(err).startswith(f"{path}:{line}: ")


JOINT_NAMES = ("Hips", "Chest")
FOREIGN = ["{", "}", "JOINT", "End Site", "OFFSET", "CHANNELS", "3", "x", "MOTION", "Frames:",
           "nan", "1e999", "ROOT", "Zrotation"]


def damaged_files():
    """Every damage of SMALL that leaves no valid BVH file (``why``, text): each token
    of the format has one place in the grammar, so a token deleted, a foreign token
    inserted before any token or at the end, a character of a keyword, brace, number or
    channel name replaced (by ``#``, ``é`` or NUL; in keywords and braces also by a
    space or newline), or the file cut before its last value, is a defect.  Not
    damage: whitespace in a number (``10`` -> ``1 `` is the number 1), a renamed joint
    (names are free), a changed case in a channel name (read case-insensitively)."""
    tokens = list(re.finditer(r"\S+", SMALL))
    for m in tokens:
        yield f"deleted {m[0]!r}", SMALL[:m.start()] + SMALL[m.end():]
    for at in [m.start() for m in tokens] + [len(SMALL)]:
        for piece in FOREIGN:
            yield f"{piece!r} inserted at {at}", f"{SMALL[:at]}{piece} {SMALL[at:]}"
    for m in tokens:
        if m[0] in JOINT_NAMES:
            continue
        keyword = not re.fullmatch(r"[\d.]+|[XYZ](position|rotation)", m[0])
        for k in range(m.start(), m.end()):
            for c in ("#", "\xe9", "\x00", *((" ", "\n") if keyword else ())):
                yield f"{SMALL[k]!r} of {m[0]!r} -> {c!r}", SMALL[:k] + c + SMALL[k + 1:]
    for n in range(len(SMALL.rstrip())):
        yield f"cut at {n}", SMALL[:n]


def test_every_damaged_file_is_rejected_with_its_line(tmp_path):
    path = tmp_path / "damaged.bvh"
    accepted, checked = [], 0
    for why, text in damaged_files():
        path.write_bytes(text.encode("latin-1"))
        try:
            load_bvh(path)
        except BvhError as err:
            # The line of the defect; one past the last line when something is missing.
            assert 1 <= err.line <= text.count("\n") + 2 and str(err).startswith(
                f"{path}:{err.line}: "), (why, str(err))
        else:
            accepted.append(why)
        checked += 1
    assert checked > 2000 and not accepted, accepted


def test_damage_that_leaves_a_valid_file_is_read_as_written(tmp_path):
    """What the reader cannot refuse, since the result is valid BVH: whitespace (the
    hierarchy is read by tokens), a missing last newline, a renamed joint, other
    digits.  It reads what the file says."""
    clip = load_bvh(write(tmp_path, SMALL))
    hierarchy, motion = SMALL.split("MOTION")
    for text in (hierarchy.replace("  ", "\t").replace("\n", "\r\n") + "MOTION" + motion,
                 re.sub(r"\s*([{}])\s*", r"\1", hierarchy) + "\nMOTION" + motion,
                 SMALL.rstrip("\n")):
        same = load_bvh(write(tmp_path, text))
        assert same.joint_names == clip.joint_names and same.channels == clip.channels
        assert np.array_equal(same.offsets, clip.offsets)
        assert np.array_equal(same.frames, clip.frames)
    renamed = load_bvh(write(tmp_path, SMALL.replace("Chest", "Ch#st")))
    assert renamed.joint_names == ("Hips", "Ch#st")
    digits = load_bvh(write(tmp_path, SMALL.replace("OFFSET 0 10 0", "OFFSET 0 1 0").replace(
        " 40 ", " 47 ")))
    assert digits.offsets[1].tolist() == [0.0, 1.0, 0.0] and digits.frames[1, 6] == 47.0


def test_truncated_gzip_names_the_line_it_reached(tmp_path):
    raw = gzip.decompress(MB_CLIP.read_bytes())
    packed = gzip.compress(raw)
    path = tmp_path / "cut.bvh.gz"
    path.write_bytes(packed[: len(packed) // 2])
    with pytest.raises(BvhError) as info:
        load_bvh(path)
    assert "truncated gzip" in info.value.message
    # The line reached is somewhere in the middle of the file.
    assert 1 < info.value.line < raw.count(b"\n")


def test_corrupt_gzip_raises_bvh_error(tmp_path):
    packed = bytearray(MB_CLIP.read_bytes())
    packed[len(packed) // 3: len(packed) // 3 + 64] = bytes(64)
    path = tmp_path / "corrupt.bvh.gz"
    path.write_bytes(bytes(packed))
    with pytest.raises(BvhError):
        load_bvh(path)


def test_missing_file_raises_bvh_error(tmp_path):
    with pytest.raises(BvhError):
        load_bvh(tmp_path / "nothing.bvh")


@pytest.mark.parametrize("source", [MB_CLIP, DAZ_CLIP])
def test_gzip_plain_and_crlf_agree(tmp_path, source):
    raw = gzip.decompress(source.read_bytes())
    plain = tmp_path / source.name.removesuffix(".gz")
    plain.write_bytes(raw)
    crlf = tmp_path / "crlf.bvh"
    crlf.write_bytes(raw.replace(b"\r\n", b"\n").replace(b"\n", b"\r\n"))
    a, b, c = load_bvh(source), load_bvh(plain), load_bvh(crlf)
    for other in (b, c):
        assert other.joint_names == a.joint_names
        assert other.channels == a.channels
        assert np.array_equal(other.offsets, a.offsets)
        assert np.array_equal(other.end_site_offsets, a.end_site_offsets)
        assert np.array_equal(other.frames, a.frames)
        assert other.frame_time == a.frame_time
    assert a.name == b.name == source.name.split(".")[0]


def test_rigs_and_units():
    mb, daz = load_bvh(MB_CLIP), load_bvh(DAZ_CLIP)
    assert (mb.rig, daz.rig) == ("cmu_mb", "cmu_daz")
    assert len(mb.joint_names) == 31 and len(daz.joint_names) == 43
    assert mb.unit_scale == pytest.approx(0.056444, abs=1e-6)
    assert daz.unit_scale == 0.01
    # Daz End Sites are indented oddly; every leaf joint must still get its End Site.
    leaves = set(range(len(daz.joint_names))) - set(daz.parents.tolist())
    assert set(daz.end_site_parents.tolist()) == leaves
    for clip in (mb, daz):
        pos, _ = bvh_fk(clip, [0])
        hips_height = pos[0, 0, 1]
        assert 0.8 < hips_height < 1.1          # metres: a person


def reference_fk(clip, frame: int) -> np.ndarray:
    """Joint positions in file units with scipy, 4×4 matrices, one joint at a time."""
    world = []
    values = clip.frames[frame]
    start = 0
    for j, chans in enumerate(clip.channels):
        vals = values[start:start + len(chans)]
        start += len(chans)
        rot_axes = "".join(c[0] for c in chans if c.endswith("rotation"))
        rot_vals = [v for c, v in zip(chans, vals) if c.endswith("rotation")]
        local = np.eye(4)
        local[:3, :3] = Rotation.from_euler(rot_axes, rot_vals, degrees=True).as_matrix()
        local[:3, 3] = clip.offsets[j] + [sum(v for c, v in zip(chans, vals) if c == a + "position")
                                          for a in "XYZ"]
        p = clip.parents[j]
        world.append(local if p < 0 else world[p] @ local)
    return np.array([m[:3, 3] for m in world])


@pytest.mark.parametrize("source", [MB_CLIP, DAZ_CLIP])
def test_bvh_fk_matches_a_matrix_reference(source):
    clip = load_bvh(source)
    frames = [0, 1, clip.n_frames // 2, clip.n_frames - 1]
    pos, rot = bvh_fk(clip, frames)
    for k, f in enumerate(frames):
        assert np.allclose(pos[k], reference_fk(clip, f) * clip.unit_scale, atol=1e-9)
    assert np.allclose(np.linalg.norm(rot, axis=-1), 1.0)
    all_pos, _ = bvh_fk(clip)
    assert all_pos.shape == (clip.n_frames, len(clip.joint_names), 3)
    assert np.array_equal(all_pos[frames], pos)
