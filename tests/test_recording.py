"""Recording file (DESIGN §6): writing, reading, truncation, bad files, a killed writer."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import tracemalloc
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common.wire import schema
from common.wire.recording import (FORMAT, RecordingError, RecordingReader, RecordingWriter,
                                   open_recording, read_messages)

PROJECT_ROOT = Path(__file__).resolve().parents[1]
IMU_NAMES = ("root", "larm", "rarm", "lleg", "rleg", "head")


def imu_payload(seq: int) -> bytes:
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (6, 1))
    return schema.encode(schema.ImuBundle("body0", seq, 100.0 + seq, IMU_NAMES, quat,
                                          np.ones(6, dtype=bool)))


def depth_payload(seq: int, width=320, height=240) -> bytes:
    image = np.full((height, width), 1000 + seq, dtype=np.uint16)
    return schema.encode(schema.DepthFrame.from_image(
        image, sensor="cam0", seq=seq, t=100.0 + seq, fx=287.5, fy=287.5, cx=159.5, cy=119.5))


def write_recording(path, records, meta=None, **kwargs):
    with RecordingWriter(path, {"clip": "test"} if meta is None else meta, created=12.5,
                         **kwargs) as writer:
        for record in records:
            writer.write(*record)
    return path


def pack_file(path, *objects) -> Path:
    path.write_bytes(b"".join(msgpack.packb(o, use_bin_type=True) for o in objects))
    return path


HEADER = {"format": FORMAT, "version": 1, "created": 1.0, "meta": {}}


# --- round trip -------------------------------------------------------------------------

def test_write_and_read_back(tmp_path):
    records = [("fusepose/imu/body0", 100.0 + i / 3, imu_payload(i)) for i in range(5)]
    records.append(("fusepose/depth/cam0", 200, depth_payload(0)))
    meta = {"bvh": "01_01.bvh", "fps": 30, "camera_from_world": np.eye(4),
            "seed": np.int64(3), "noise": {"depth_sigma": np.float32(0.5)}}
    path = write_recording(tmp_path / "a.rec", records, meta)
    with open_recording(path) as rec:
        assert rec.header["format"] == FORMAT and rec.header["version"] == 1
        assert rec.header["created"] == 12.5
        assert rec.meta == {"bvh": "01_01.bvh", "fps": 30, "camera_from_world": np.eye(4).tolist(),
                            "seed": 3, "noise": {"depth_sigma": 0.5}}
        got = list(rec)
        assert not rec.truncated
    assert got == [(k, float(t), p) for k, t, p in records]
    assert isinstance(got[-1][1], float)
    assert list(rec) == got  # a reader can be iterated again


def test_header_only_file(tmp_path):
    path = write_recording(tmp_path / "empty.rec", [])
    rec = RecordingReader(path)
    assert list(rec) == [] and not rec.truncated and rec.meta == {"clip": "test"}


def test_records_are_readable_while_the_writer_is_open(tmp_path):
    path = tmp_path / "live.rec"
    with RecordingWriter(path, {}) as writer:
        for i in range(3):
            writer.write("k", float(i), imu_payload(i))
            assert len(list(RecordingReader(path))) == i + 1
        assert writer.records == 3


def test_writers_on_several_threads_do_not_interleave(tmp_path):
    path = tmp_path / "threads.rec"
    with RecordingWriter(path, {}) as writer:
        def produce(thread):
            for i in range(200):
                writer.write(f"fusepose/imu/body{thread}", float(i), imu_payload(i))
        threads = [threading.Thread(target=produce, args=(n,)) for n in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    records = list(RecordingReader(path))
    assert len(records) == 800
    for n in range(4):
        mine = [(t, p) for k, t, p in records if k == f"fusepose/imu/body{n}"]
        assert mine == [(float(i), imu_payload(i)) for i in range(200)]


def test_flush_every_and_fsync_still_write_everything(tmp_path):
    records = [("k", float(i), imu_payload(i)) for i in range(10)]
    for n, kwargs in enumerate(({"flush_every": 4}, {"fsync": True})):
        path = write_recording(tmp_path / f"{n}.rec", records, **kwargs)
        assert list(RecordingReader(path)) == records


def test_reading_is_incremental(tmp_path):
    path = write_recording(tmp_path / "big.rec",
                           (("fusepose/depth/cam0", float(i), depth_payload(i)) for i in range(100)))
    assert path.stat().st_size > 100 * 320 * 240 * 2
    tracemalloc.start()
    try:
        count = sum(1 for _ in RecordingReader(path))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert count == 100
    assert peak < 6 << 20  # a few records' worth, not the 15 MB file


# --- truncation -------------------------------------------------------------------------------

def test_truncation_anywhere_in_the_last_record(tmp_path):
    records = [("fusepose/imu/body0", float(i), imu_payload(i)) for i in range(3)]
    full = write_recording(tmp_path / "full.rec", records).read_bytes()
    start = len(write_recording(tmp_path / "two.rec", records[:2]).read_bytes())
    cut_path = tmp_path / "cut.rec"
    cut_path.write_bytes(full)
    for cut in range(len(full) - 1, start - 1, -1):
        os.truncate(cut_path, cut)
        rec = RecordingReader(cut_path)
        assert list(rec) == records[:2], cut
        assert rec.truncated == (cut > start), cut


def test_truncated_header_is_an_error(tmp_path):
    full = write_recording(tmp_path / "full.rec", []).read_bytes()
    for cut in (0, 1, len(full) // 2, len(full) - 1):
        (tmp_path / "cut.rec").write_bytes(full[:cut])
        with pytest.raises(RecordingError, match="cut.rec"):
            RecordingReader(tmp_path / "cut.rec")


CHILD = """
import sys
import numpy as np
from common.wire import schema
from common.wire.recording import RecordingWriter

image = np.arange(320 * 240, dtype=np.uint16).reshape(240, 320)
with RecordingWriter(sys.argv[1], {"who": "child"}) as writer:
    seq = 0
    while True:
        frame = schema.DepthFrame.from_image(image, sensor="cam0", seq=seq, t=float(seq),
                                             fx=287.5, fy=287.5, cx=159.5, cy=119.5)
        writer.write("fusepose/depth/cam0", float(seq), schema.encode(frame))
        print(seq, flush=True)
        seq += 1
"""


def test_writer_killed_mid_run_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.rec"
    line = "-1"
    with subprocess.Popen([sys.executable, "-c", CHILD, str(path)], cwd=PROJECT_ROOT,
                          stdout=subprocess.PIPE, text=True) as child:
        try:
            for line in child.stdout:
                if int(line) >= 40:
                    break
            os.kill(child.pid, signal.SIGKILL)
        finally:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    reported = int(line)
    rec = RecordingReader(path)
    assert rec.meta == {"who": "child"}
    seqs = [schema.decode_depth(payload).seq for _, _, payload in rec]
    assert len(seqs) >= reported + 1  # every record the child finished
    assert seqs == list(range(len(seqs)))


# --- not a recording ---------------------------------------------------------------------------

def test_random_bytes_are_not_a_recording(tmp_path):
    rng = np.random.default_rng(7)
    path = tmp_path / "noise.bin"
    for size in [0, 1, 2, 5, 17, 100, 1000, 10000] * 25:
        path.write_bytes(rng.bytes(size))
        with pytest.raises(RecordingError, match="noise.bin"):
            RecordingReader(path)


def test_random_bytes_after_the_header_raise_or_truncate(tmp_path):
    rng = np.random.default_rng(8)
    head = write_recording(tmp_path / "h.rec", [("k", 1.0, b"x")]).read_bytes()
    path = tmp_path / "tail.rec"
    errors = 0
    for _ in range(300):
        path.write_bytes(head + rng.bytes(int(rng.integers(1, 200))))
        rec = RecordingReader(path)
        try:
            got = list(rec)
        except RecordingError as exc:
            errors += 1
            assert "tail.rec" in str(exc) and "record 1" in str(exc)
        else:
            # Only a prefix of an object (e.g. a huge length) can end the file silently.
            assert got == [("k", 1.0, b"x")] and rec.truncated
    assert errors > 250


@pytest.mark.parametrize("header", [
    {"format": "something-else", "version": 1, "created": 1.0, "meta": {}},
    {"version": 1, "created": 1.0, "meta": {}},
    {**HEADER, "version": 2},
    {**HEADER, "version": True},
    {**HEADER, "version": "1"},
    {**HEADER, "meta": [1, 2]},
    {k: v for k, v in HEADER.items() if k != "meta"},
    {**HEADER, "created": "yesterday"},
    ["fusepose/imu/body0", 1.0, b"payload"],
    "fusepose-recording",
])
def test_bad_header(tmp_path, header):
    path = pack_file(tmp_path / "bad.rec", header, ["k", 1.0, b"p"])
    with pytest.raises(RecordingError, match=r"bad\.rec: header at byte 0"):
        RecordingReader(path)


@pytest.mark.parametrize("record", [
    [1, 1.0, b"p"], ["k", "1.0", b"p"], ["k", True, b"p"], ["k", math.nan, b"p"],
    ["k", 1.0, "p"], ["k", 1.0], ["k", 1.0, b"p", 4], {"k": 1.0}, b"payload", None,
])
def test_bad_record_names_file_index_and_offset(tmp_path, record):
    good = ["fusepose/imu/body0", 1.0, b"p"]
    path = pack_file(tmp_path / "bad.rec", HEADER, good, record, good)
    offset = len(msgpack.packb(HEADER)) + len(msgpack.packb(good))
    rec = RecordingReader(path)
    with pytest.raises(RecordingError, match=rf"bad\.rec: record 1 at byte {offset}"):
        list(rec)


def test_invalid_msgpack_in_the_middle(tmp_path):
    path = tmp_path / "bad.rec"
    head = msgpack.packb(HEADER)
    path.write_bytes(head + b"\xc1" + msgpack.packb(["k", 1.0, b"p"]))
    with pytest.raises(RecordingError, match=rf"record 0 at byte {len(head)}: not msgpack"):
        list(RecordingReader(path))


def test_missing_file(tmp_path):
    with pytest.raises(RecordingError, match="nothing.rec"):
        RecordingReader(tmp_path / "nothing.rec")


# --- writer arguments ---------------------------------------------------------------------------

@pytest.mark.parametrize("meta", [None, [1], {"bad": object()}, {"big": 2 ** 70}])
def test_bad_meta_leaves_no_file(tmp_path, meta):
    with pytest.raises(RecordingError):
        RecordingWriter(tmp_path / "m.rec", meta)
    assert not (tmp_path / "m.rec").exists()


@pytest.mark.parametrize("key, t_recv, payload", [
    ("", 1.0, b"p"), (3, 1.0, b"p"), ("k", math.inf, b"p"), ("k", "now", b"p"),
    ("k", True, b"p"), ("k", 1.0, "text"), ("k", 1.0, None),
])
def test_bad_write_arguments(tmp_path, key, t_recv, payload):
    with RecordingWriter(tmp_path / "w.rec", {}) as writer:
        with pytest.raises(RecordingError):
            writer.write(key, t_recv, payload)
    assert list(RecordingReader(tmp_path / "w.rec")) == []


def test_write_after_close(tmp_path):
    writer = RecordingWriter(tmp_path / "w.rec", {})
    writer.close()
    writer.close()
    with pytest.raises(RecordingError, match="closed"):
        writer.write("k", 1.0, b"p")


def test_bad_flush_every(tmp_path):
    with pytest.raises(RecordingError):
        RecordingWriter(tmp_path / "w.rec", {}, flush_every=0)


def test_unwritable_path(tmp_path):
    with pytest.raises(RecordingError, match="cannot create"):
        RecordingWriter(tmp_path / "no" / "such" / "dir.rec", {})


# --- decoded messages ------------------------------------------------------------------------------

def test_read_messages_filters_decodes_and_counts(tmp_path):
    records = [
        ("fusepose/imu/body0", 1.0, imu_payload(0)),
        ("fusepose/depth/cam0", 1.1, depth_payload(0, 16, 12)),
        ("fusepose/imu/body0", 1.2, b"\xc1"),
        ("fusepose/imux/other", 1.3, imu_payload(9)),
        ("fusepose/imu/body0", 1.4, imu_payload(1)),
    ]
    path = write_recording(tmp_path / "m.rec", records)
    everything = list(read_messages(path))
    assert [(k, t) for k, t, _ in everything] == [(k, t) for k, t, p in records if p != b"\xc1"]
    counters = schema.RejectCounter()
    imu = list(read_messages(path, key_prefix="fusepose/imu/", counters=counters))
    assert [m.seq for _, _, m in imu] == [0, 1]
    assert all(isinstance(m, schema.ImuBundle) for _, _, m in imu)
    snap = counters.snapshot()
    assert (snap["accepted"], snap["rejected"], snap["reasons"]) == (2, 1, {"not-msgpack": 1})
    assert snap["keys"]["fusepose/imu/body0"]["rejected"] == 1
    depth = list(read_messages(path, key_prefix="fusepose/depth"))
    assert depth[0][2].image_u16().shape == (12, 16)
