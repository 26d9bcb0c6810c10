"""Bad input: malformed messages over zenoh, corrupt recording files.

The flood: more than 10,000 malformed messages (random bytes, truncated
msgpack, a wrong type in one field, huge declared sizes, NaN/Inf, wrong
versions, wrong or missing schema fields) on ``depth/flood``, ``imu/flood``,
``pose/flood`` and ``truth/flood`` of the replay stack (tests/stack.py: its
tracker subscribes depth/* and imu/*), with a recorder, a VMC bridge and a
web viewer (a WebSocket client watching it, so that it decodes depth too)
started for the purpose; besides, valid messages with future versions and a
scripted ``seq`` order (duplicates, late ones), and real IMU and depth
messages of the stack published again (duplicates).  Afterwards every
process is alive and answers info, every malformed message is accounted
for in each subscriber's info (rejected, or replaced unseen in a
newest-wins inbox), and the tracker is tracking.

Corrupt recordings (random bytes, empty, truncated header, a header then
garbage, a third cut out of the middle, bit flips, a bad header, the file
cut in half) go to ``fusepose info``, ``export``, ``eval`` and ``gateway
depth --source replay``: exit status 2 with one line on stderr, or 0 where
the format says the damage is harmless (a truncated last record).
"""
from __future__ import annotations

import functools
import json
import random
import threading
import time
import zlib
from collections import Counter
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
import zenoh
from websockets.sync.client import connect as ws_connect

from common.net.transport import Keys, free_port, loopback_config
from common.sensors import IMU_NAMES
from common.skeleton import JOINTS, PARENTS
from common.wire import schema
from common.wire.rec_info import SeqGaps
from common.wire.recording import RecordingReader
from services import cli
from stack import HANG_BOUND_S, TRACKER, wait_until

FAMILIES = {"depth": 3000, "imu": 3500, "pose": 3000, "truth": 1000}   # malformed, per key
BURST, PAUSE_S = 100, 0.04          # about 2500 messages a second
BIG = 4 << 20                       # a few payloads of this many random bytes
REPLAYED = {"imu": 200, "depth": 20}   # real stack messages published again
SEQ_SCRIPT = [*range(10), *range(15, 20), 17, 12, *range(20, 30)]
MINE = {"rec": "bi-rec", "vmc": "bi-vmc", "view": "bi-view"}
# Who subscribes to each flood key, and through which inbox (its key expression).
SUBSCRIBERS = {TRACKER: ("depth", "imu"), MINE["rec"]: ("depth", "imu", "pose", "truth"),
               MINE["vmc"]: ("pose",), MINE["view"]: ("pose", "depth")}
NEWEST_WINS = {(TRACKER, "depth"), (MINE["view"], "pose"), (MINE["view"], "depth")}


# --- messages ------------------------------------------------------------------------

def pose_map(seq: int, kind: str = "pose") -> dict:
    msg = schema.PoseMessage(
        type=kind, source="flood", seq=seq, t=time.time(), t_pub=time.time(), joints=JOINTS,
        parents=PARENTS, position=np.zeros((len(JOINTS), 3)),
        rotation=np.tile([1.0, 0.0, 0.0, 0.0], (len(JOINTS), 1)), state="tracking",
        lookup="optical", visibility={"body": 0.5}, energy=1.0,
        in_view=1.0 if kind == "truth" else None)
    return msg.to_map()


def template(family: str) -> dict:
    """A valid message of the family, as a msgpack map."""
    if family == "depth":
        return schema.DepthFrame.from_image(
            np.full((6, 8), 1500, np.uint16), sensor="flood", seq=1, t=time.time(),
            fx=5.0, fy=5.0, cx=4.0, cy=3.0).to_map()
    if family == "imu":
        return schema.ImuBundle("flood", 1, time.time(), IMU_NAMES,
                                np.tile([1.0, 0.0, 0.0, 0.0], (6, 1)), np.ones(6, bool)).to_map()
    return pose_map(1, family)


def _pack(m) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def _wrong_type(value, rng: random.Random):
    if isinstance(value, (bytes, str)):
        other = "text" if isinstance(value, bytes) else b"x"
        return rng.choice([5, 1.5, [1], {"a": 1}, other])
    if isinstance(value, (bool, int, float)) or value is None:
        return rng.choice(["12", [1.0], {"a": 1}, b"\x01"])
    if isinstance(value, list):   # the whole list, or one element
        if value and rng.random() < 0.5:
            bad = list(value)
            bad[rng.randrange(len(bad))] = {"x": 1} if isinstance(bad[0], str) else "x"
            return bad
        return rng.choice(["abc", 5, {"x": 1}])
    return rng.choice([[1, 2], "x", 3])          # a map (visibility)


def _non_finite(m: dict, family: str, rng: random.Random) -> None:
    value = rng.choice([float("nan"), float("inf"), float("-inf")])
    fields = {"depth": ["t", "fx", "fy", "cx", "cy", "scale"], "imu": ["t", "quat"],
              "pose": ["t", "t_pub", "position", "rotation", "energy", "visibility"]}
    name = rng.choice(fields.get(family, fields["pose"]))
    if isinstance(m[name], list):
        m[name][rng.randrange(len(m[name]))] = value
    elif isinstance(m[name], dict):
        m[name] = {k: value for k in m[name]}
    else:
        m[name] = value


@functools.cache
def _zlib_bomb() -> bytes:
    return zlib.compress(bytes(10**7), 9)      # 10 MB of zeros in about 10 kB


def _huge(m: dict, family: str, rng: random.Random) -> bytes:
    raw = [b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff" + bytes(100),
           b"\xdb\xff\xff\xff\xff" + b"abc"]
    names = [f"s{i}" for i in range(5000)]
    options = {"depth": [("width", 10**6), ("height", 10**6), ("width", 0), ("data", b""),
                         ("data", m.get("data", b"") + b"xx")],
               "imu": [("names", names), ("quat", [1.0] * 40_000), ("ok", [True] * 10_000)],
               "pose": [("joints", names), ("position", [0.0] * 30_000), ("parents", [-1] * 5_000)]}
    choice = rng.randrange(len(raw) + 2)
    if choice < len(raw):
        return raw[choice]
    if family == "depth" and choice == len(raw):          # a zlib bomb
        m.update(encoding="u16+zlib", data=_zlib_bomb())
        return _pack(m)
    name, value = rng.choice(options.get(family, options["pose"]))
    m[name] = value
    return _pack(m)


def malformed(family: str, kind: str, rng: random.Random) -> bytes:
    """One malformed payload of ``kind`` for the keys of ``family``."""
    m = template(family)
    if kind == "random":
        return rng.randbytes(rng.randint(1, 2048))
    if kind == "truncated":
        packed = _pack(m)
        return packed[:rng.randrange(len(packed))]
    if kind == "wrong-type":
        name = rng.choice([k for k in m if k not in ("v", "in_view")])
        m[name] = _wrong_type(m[name], rng)
    elif kind == "non-finite":
        _non_finite(m, family, rng)
    elif kind == "huge":
        return _huge(m, family, rng)
    elif kind == "bad-version":
        version = rng.choice([None, 0, -1, "1", 1.5, True, [1], -2**63, "missing"])
        if version == "missing":
            del m["v"]
        else:
            m["v"] = version
    elif kind == "bad-schema":   # unknown or missing message type, a missing field
        what = rng.choice(["type", "missing-type", "missing-field"])
        if what == "type":
            m["type"] = rng.choice(["Depth", "", "imu2", "Pose"])
        elif what == "missing-type":
            del m["type"]
        else:
            del m[rng.choice([k for k in m if k not in ("v", "type", "in_view")])]
    return _pack(m)


KINDS = ("random", "truncated", "wrong-type", "huge", "non-finite", "bad-version", "bad-schema")


def flood_payloads(rng: random.Random) -> list[tuple[str, str, bytes]]:
    """(family, kind, payload) for every malformed message, shuffled."""
    out = [(family, kind, malformed(family, kind, rng))
           for family, n in FAMILIES.items() for kind in (KINDS[i % len(KINDS)] for i in range(n))]
    out += [(family, "big-random", rng.randbytes(BIG)) for family in FAMILIES for _ in range(2)]
    rng.shuffle(out)
    return out


def valid_extras() -> list[tuple[str, bytes]]:
    """Accepted messages: the scripted seq order on pose/flood, future versions."""
    out = []
    for i, seq in enumerate(SEQ_SCRIPT):
        m = pose_map(seq)
        if i % 3 == 0:
            m.update(v=(2, 7, 2**31)[i % 9 // 3], added_in_a_future_version={"x": [1, 2]})
        out.append(("pose", _pack(m)))
    return out


# --- the flood ---------------------------------------------------------------------------

def reject_counts(info: dict, prefix: str) -> dict[str, int]:
    keys = info["messages"]["keys"]
    return {f: keys.get(f"{prefix}/{f}/flood", {}).get("rejected", 0) for f in FAMILIES}


def inbox_drops(info: dict, prefix: str) -> dict[str, int]:
    return {f: info["inputs"].get(f"{prefix}/{f}/*", {}).get("dropped", 0) for f in FAMILIES}


class Watcher:
    """A WebSocket client of the viewer (so the viewer builds frames, depth included)."""

    def __init__(self, url: str):
        self.frames = Counter()
        self._url = url.replace("http://", "ws://") + "ws"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        with ws_connect(self._url, open_timeout=HANG_BOUND_S) as ws:
            while not self._stop.is_set():
                try:
                    frame = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                except Exception:   # the viewer went away: the test sees it in the counts
                    return
                kind = "depth" if isinstance(frame, bytes) else json.loads(frame)["type"]
                self.frames[kind] += 1

    def close(self) -> Counter:
        self._stop.set()
        self._thread.join(HANG_BOUND_S)
        return self.frames


def _capture(session: zenoh.Session, keys: Keys) -> dict[str, list[tuple[str, bytes]]]:
    """About a second of the stack's own depth and IMU messages, to publish again."""
    got = {"depth": [], "imu": []}

    def keep(sample):
        family, name = str(sample.key_expr).split("/")[-2:]
        if name not in ("warmup", "flood"):
            got[family].append((str(sample.key_expr), sample.payload.to_bytes()))

    subs = [session.declare_subscriber(keys.depth("*"), keep),
            session.declare_subscriber(keys.imu("*"), keep)]
    wait_until(lambda: all(len(got[f]) >= n for f, n in REPLAYED.items()))
    for sub in subs:
        sub.undeclare()
    return {f: got[f][-n:] for f, n in REPLAYED.items()}


def _warm_up(session, client, prefix: str) -> bool:
    """Junk on */warmup until every subscriber counts it: every subscription is routed."""
    def counted():
        for family in FAMILIES:
            session.put(f"{prefix}/{family}/warmup", b"\xc1")
        for name, families in SUBSCRIBERS.items():
            info = client.info(name)
            keys = info["messages"]["keys"] if info else {}
            wanted = [f for f in families if (name, f) != (MINE["view"], "depth")]
            if not all(keys.get(f"{prefix}/{f}/warmup", {}).get("rejected") for f in wanted):
                return False
        return True
    return bool(wait_until(counted, step=0.2))


def _settled(client) -> dict:
    """Info of every subscriber once the recorder stopped writing new flood records."""
    last = None
    for _ in range(int(HANG_BOUND_S / 0.5)):
        time.sleep(0.5)
        keys = client.info(MINE["rec"])["stats"]["keys"]
        records = sum(v["records"] for k, v in keys.items() if k.endswith("/flood"))
        if records == last:
            break
        last = records
    return {name: client.info(name) for name in SUBSCRIBERS}


@pytest.fixture(scope="module")
def flooded(replay_stack, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad-input")
    procs, prefix = replay_stack.procs, replay_stack.prefix
    keys = Keys(prefix)
    recording = tmp / "flood.rec"
    procs.start(MINE["rec"], "record", "-o", str(recording), "--name", MINE["rec"])
    procs.start(MINE["vmc"], "vmc", "--port", str(free_port()), "--name", MINE["vmc"])
    procs.start(MINE["view"], "view", "--port", "0", "--name", MINE["view"])
    rng = random.Random(6)
    payloads = flood_payloads(rng)
    extras = valid_extras()
    conf = loopback_config(connect=[replay_stack.port], mode="client", shared_memory=False)
    with zenoh.open(conf) as session, replay_stack.client(tracker=TRACKER) as client:
        assert _warm_up(session, client, prefix), procs.logs_text()
        url = client.info(MINE["view"])["config"]["http"]
        watcher = Watcher(url)
        replayed = _capture(session, keys)
        before = {name: client.info(name) for name in SUBSCRIBERS}
        with replay_stack.client(tracker=TRACKER, buffer=4096) as poses:
            frames = [depth_frames(client)]
            t_flood = time.time()
            sent = _flood(session, prefix, payloads, extras, replayed)
            t_end = time.time()
            frames.append(depth_frames(client))
            during = list(poses.poses(timeout=0))
        tracking_at = wait_until(lambda: (p := client.latest(timeout=1.0)) and p.t_recv > t_end
                                 and p.state == "tracking" and p.t_recv)
        after = _settled(client)
        seen = watcher.close()
        alive = {name: bool(client.info(name)) for name in
                 [*SUBSCRIBERS, "replay-depth", "replay-imu", "router"]}
    running = {name: procs.procs[name].poll() is None
               for name in ("tracker", "replay-depth", "replay-imu", "router", *MINE.values())}
    codes = {name: procs.stop(name) for name in MINE.values()}
    print(accounting(prefix, before, after, sent), f"\nflood {t_end - t_flood:.1f} s, "
          f"{len(during) / (t_end - t_flood):.1f} poses/s during it "
          f"({dict(Counter(p.state for p in during))}); first tracking pose "
          f"{(tracking_at or t_end) - t_end:.2f} s after it; viewer frames {dict(seen)}; "
          f"depth frames published / tracked during it: "
          f"{frames[1][0] - frames[0][0]} / {frames[1][1] - frames[0][1]}")
    yield SimpleNamespace(prefix=prefix, sent=sent, payloads=payloads, before=before,
                          after=after, t_flood=t_flood, t_end=t_end, tracking_at=tracking_at,
                          watched=seen, alive=alive, running=running, codes=codes,
                          recording=recording, procs=procs)


def accounting(prefix: str, before: dict, after: dict, sent: Counter) -> str:
    """A table: per subscriber and flood key, sent, rejected, dropped by the inbox."""
    lines = [f"{'subscriber':<10} {'key':<12} {'sent':>6} {'rejected':>9} {'inbox dropped':>14}"]
    for name, families in SUBSCRIBERS.items():
        for f in families:
            rej = reject_counts(after[name], prefix)[f] - reject_counts(before[name], prefix)[f]
            drop = inbox_drops(after[name], prefix)[f] - inbox_drops(before[name], prefix)[f]
            n = sum(v for (fam, _), v in sent.items() if fam == f)
            lines.append(f"{name:<10} {f + '/flood':<12} {n:6d} {rej:9d} {drop:14d}")
    reasons = {name: after[name]["messages"]["reasons"] for name in SUBSCRIBERS}
    lines.append(f"sent by kind: {dict(sorted(Counter(k for _, k in sent.elements()).items()))}")
    lines.append(f"reasons: {json.dumps(reasons)}")
    return "\n".join(lines)


def spread(*groups: list) -> list:
    """The items of every group in one list, each group spread evenly over it in its order."""
    keyed = [((j + 0.5) / len(g), item) for g in groups for j, item in enumerate(g)]
    return [item for _, item in sorted(keyed, key=lambda x: x[0])]


def depth_frames(client) -> tuple[int, int]:
    """Depth frames the stack's gateway published and its tracker tracked so far."""
    published = client.info("replay-depth")["stats"]["published"].get("depth", 0)
    return published, client.info(TRACKER)["stats"]["frames_tracked"]


def _flood(session, prefix: str, payloads, extras, replayed) -> Counter:
    """Publish everything in bursts: the malformed messages, the valid extras in their
    order, the replayed ones (newest first: each one below the last) on their own keys;
    the count per (family, kind) of the malformed ones."""
    sent = Counter()
    schedule = spread([(f"{prefix}/{family}/flood", payload, (family, kind))
                       for family, kind, payload in payloads],
                      [(f"{prefix}/{family}/flood", payload, None) for family, payload in extras],
                      *([(key, payload, None) for key, payload in reversed(msgs)]
                        for msgs in replayed.values()))
    for i, (key, payload, what) in enumerate(schedule):
        session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        if what is not None:
            sent[what] += 1
        if i % BURST == BURST - 1:
            time.sleep(PAUSE_S)
    return sent


def test_the_flood_is_over_10000_malformed_messages_of_every_kind(flooded):
    assert sum(flooded.sent.values()) >= 10_000
    assert {kind for _, kind in flooded.sent} == {*KINDS, "big-random"}
    for family, kind, payload in flooded.payloads:       # each one is really malformed
        with pytest.raises(schema.SchemaError):
            schema.decode(payload)
    for _, payload in valid_extras():
        schema.decode_pose(payload)


def test_every_process_is_alive_and_answers_info(flooded):
    assert all(flooded.running.values()), (flooded.running, flooded.procs.logs_text())
    assert all(flooded.alive.values()), flooded.alive
    assert flooded.codes == {name: 0 for name in MINE.values()}     # clean SIGTERM after it


def _sent(flooded, family: str) -> int:
    return sum(n for (f, _), n in flooded.sent.items() if f == family)


@pytest.mark.parametrize("name", list(SUBSCRIBERS))
def test_each_subscriber_accounts_for_the_malformed_messages(flooded, name):
    before, after, prefix = flooded.before[name], flooded.after[name], flooded.prefix
    rejected = {f: n - reject_counts(before, prefix)[f]
                for f, n in reject_counts(after, prefix).items()}
    dropped = {f: n - inbox_drops(before, prefix)[f]
               for f, n in inbox_drops(after, prefix).items()}
    assert set(after["messages"]["reasons"]) <= set(schema.REASONS)
    for family in SUBSCRIBERS[name]:
        sent = _sent(flooded, family)
        assert rejected[family] <= sent, (family, rejected)
        # What a newest-wins inbox replaced or a FIFO dropped was never decoded; the
        # viewer decodes depth only when due for a browser (10 Hz): most go unread.
        if (name, family) != (MINE["view"], "depth"):
            assert rejected[family] + dropped[family] >= 0.9 * sent, (family, rejected, dropped)
        # Really decoded: a FIFO decodes most; a busy newest-wins consumer at least some.
        floor = 1 if (name, family) in NEWEST_WINS else 0.1 * sent
        assert rejected[family] >= floor, (family, rejected, dropped)


def test_the_recorder_keeps_every_payload_and_counts_the_seq_order(flooded):
    stats = flooded.after[MINE["rec"]]["stats"]
    flood_pose = stats["keys"][f"{flooded.prefix}/pose/flood"]
    gaps = SeqGaps()
    for seq in SEQ_SCRIPT:
        gaps.add(seq)
    assert (flood_pose["lost"], flood_pose["duplicates"], flood_pose["out_of_order"]) == \
        (gaps.lost, gaps.duplicates, gaps.out_of_order) == (4, 1, 1)
    assert flood_pose["count"] == len(SEQ_SCRIPT)       # future versions accepted
    for family, n in REPLAYED.items():                  # real messages published again
        key = next(k for k in stats["keys"] if f"/{family}/" in k and not k.endswith("flood")
                   and not k.endswith("warmup"))
        before = flooded.before[MINE["rec"]]["stats"]["keys"][key]
        # Seen again: a duplicate, a late one, or (more than 100 below the newest) a
        # sender that started again; unless the inbox dropped it (depth: 64 deep).
        again = sum(stats["keys"][key][what] - before[what]
                    for what in ("duplicates", "out_of_order", "restarts"))
        dropped = (inbox_drops(flooded.after[MINE["rec"]], flooded.prefix)[family]
                   - inbox_drops(flooded.before[MINE["rec"]], flooded.prefix)[family])
        assert again <= n and again + dropped >= 0.9 * n, (key, again, dropped)
    reader = RecordingReader(flooded.recording)
    records = sum(1 for _ in reader)
    assert records >= stats["records"] and not reader.truncated


def test_the_tracker_keeps_tracking_and_the_viewer_serving(flooded):
    assert flooded.tracking_at, flooded.procs.logs_text()
    trk = flooded.after[TRACKER]["stats"]
    assert trk["frames_tracked"] > flooded.before[TRACKER]["stats"]["frames_tracked"]
    assert flooded.watched["pose"] > 0 and flooded.watched["status"] > 0


# --- corrupt recording files -----------------------------------------------------------------

def _corrupt(source: bytes, rng: random.Random) -> dict[str, tuple[bytes, set[int]]]:
    """name -> (file content, accepted exit statuses)."""
    unpacker = msgpack.Unpacker()
    unpacker.feed(source)
    unpacker.unpack()
    header = unpacker.tell()
    n = len(source)
    flipped = bytearray(source)
    for i in rng.sample(range(header, n), 64):
        flipped[i] ^= 0xFF
    bad_header = _pack({"format": "fusepose-recording", "version": 2, "created": 1.0, "meta": {}})
    return {"random": (rng.randbytes(50_000), {2}), "empty": (b"", {2}),
            "header-cut": (source[:header // 2], {2}),
            "header-then-garbage": (source[:header] + rng.randbytes(20_000), {2}),
            "middle-cut-out": (source[:n // 3] + source[n // 2:], {2}),
            "future-version": (bad_header + source[header:], {2}),
            # The format accepts a cut last record; flipped bytes may hit only payloads.
            "bit-flips": (bytes(flipped), {0, 2}), "cut-in-half": (source[:n // 2], {0})}


@pytest.fixture(scope="module")
def corrupt_files(replay_stack, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("corrupt")
    files = {}
    for name, (content, codes) in _corrupt(replay_stack.recording.read_bytes(),
                                           random.Random(66)).items():
        path = tmp / f"{name}.rec"
        path.write_bytes(content)
        files[name] = (path, codes)
    return SimpleNamespace(files=files, tmp=tmp, db=replay_stack.db)


COMMANDS = {
    "info": lambda f, c: ["info", str(f)],
    "export": lambda f, c: ["export", str(f), "--source", "truth", "--bvh", str(c.tmp / "o.bvh")],
    "eval": lambda f, c: ["eval", str(f), "--db", str(c.db)],
    "gateway depth": lambda f, c: ["gateway", "depth", "--source", "replay", "--recording",
                                   str(f), "--speed", "100", "--no-multicast-scouting"],
}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("name", ["random", "empty", "header-cut", "header-then-garbage",
                                  "middle-cut-out", "future-version", "bit-flips",
                                  "cut-in-half"])
def test_a_corrupt_recording_gets_a_one_line_error(corrupt_files, capsys, name, command):
    path, codes = corrupt_files.files[name]
    code = cli.main(COMMANDS[command](path, corrupt_files))   # a traceback fails the test
    err = capsys.readouterr().err.strip()
    assert code in codes, (code, err)
    if code == 2:
        assert err.startswith(f"fusepose {command}: ") and "\n" not in err, err
        assert str(path) in err
