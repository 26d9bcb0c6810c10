"""``fusepose gateway depth|imu``: one sensor source published over zenoh.

The gateway opens its source first (so a missing camera or library fails at
once, before any network), then runs a ``Service`` that pulls from the
source and publishes each message on its key: ``{prefix}/depth/{sensor}``,
``{prefix}/truth/{sensor}``, ``{prefix}/imu/{sensor}``.  Messages go out as
the source produces them, never queued (newest wins downstream).  A device
that stops answering is closed and reopened with back-off while the service
keeps running; the info reply shows ``connected`` and ``reconnects``.

Exit status: 0 after a stop (SIGTERM/SIGINT) or the end of a replay, 2 for
bad arguments or data, 3 when the source is unavailable (library not
installed, no device).
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path

import msgpack

from common import config
from common.config import DataError
from common.net.service import RateMeter, Service, ServiceStopped
from common.net.transport import Keys, TransportError, add_zenoh_args, check_name, config_from_args
from common.sensors import IMU_NAMES
from common.sources import (DeviceLost, Outgoing, Source, SourceError, SourceExhausted,
                            SourceUnavailable, Tally)

log = logging.getLogger("fusepose.gateway")

DEPTH_SOURCES = ("synthetic", "replay", "realsense", "openni")
IMU_SOURCES = ("synthetic", "replay", "xsens", "serial", "slimevr")
DEFAULT_SEED = 0
BACKOFF_FIRST_S = 0.1   # first retry after a device was lost
BACKOFF_MAX_S = 1.0     # retries double up to this interval
EXIT_USAGE, EXIT_UNAVAILABLE = 2, 3


# --- command line -------------------------------------------------------------------

def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``gateway depth ...`` and ``gateway imu ...`` on a subparsers object."""
    parser = subparsers.add_parser("gateway", help="sensor gateways: depth camera or IMUs -> zenoh")
    sub = parser.add_subparsers(dest="gateway", required=True)
    depth = sub.add_parser("depth", help="depth camera gateway (synthetic, replay, realsense, openni)")
    depth.add_argument("--source", choices=DEPTH_SOURCES, default="synthetic")
    _add_common(depth, "kinect0 (synthetic), realsense0, openni0; replay: as recorded")
    g = depth.add_argument_group("camera")
    g.add_argument("--encoding", choices=("u16", "u16+zlib"),
                   help="depth encoding on the wire (default: u16+zlib; replay: as recorded)")
    g.add_argument("--fps", type=int, default=30, help="frame rate (default: 30)")
    g.add_argument("--resolution", metavar="WxH",
                   help="image size (default: 320x240 synthetic, 640x480 cameras)")
    g.add_argument("--device", help="realsense: serial number; openni: device URI "
                                    "(default: the first camera found)")
    imu = sub.add_parser("imu", help="IMU gateway (synthetic, replay, xsens, serial, slimevr)")
    imu.add_argument("--source", choices=IMU_SOURCES, default="synthetic")
    _add_common(imu, "body0")
    g = imu.add_argument_group("IMU devices")
    g.add_argument("--port", metavar="DEV", help="serial port of an xsens/serial source")
    g.add_argument("--baud", type=int, default=115200, help="baud rate (default: 115200)")
    g.add_argument("--map", metavar="DEVICE_ID=NAME", action="append", default=[],
                   help="device sensor -> IMU name (root larm rarm lleg rleg head), repeatable; "
                        "xsens: bus id or 8-hex-digit device id (default 1..6 = the six in "
                        "that order); serial: the line's sensor id (default: the names)")
    g.add_argument("--map-file", metavar="JSON", help='the map as a JSON object {"1": "root", ...}')
    g.add_argument("--rate", type=float, default=100.0, help="synthetic IMU rate in Hz (default: 100)")
    g = imu.add_argument_group("slimevr")
    g.add_argument("--udp-port", type=int, default=6969,
                   help="UDP port the SlimeVR trackers send to (default: 6969, the SlimeVR "
                        "server's; stop that server, or move one of the two)")
    g.add_argument("--udp-host", default="0.0.0.0",
                   help="address to listen on (default: every interface)")
    g.add_argument("--assign", metavar="KEY=NAME", action="append", default=[],
                   help="a tracker's sensor -> IMU name, overriding the body position it "
                        "announces; KEY: a body position (hip, waist, left_lower_leg, ... or "
                        "its id), a MAC, or MAC/sensor id; repeatable")
    g.add_argument("--drop-sensor", metavar="NAME", action="append", default=[],
                   choices=IMU_NAMES, help="report this IMU as failed (ok false), as a device "
                                           "reports a dead sensor; repeatable (fault tests)")
    return parser


def _add_common(p: argparse.ArgumentParser, sensor_default: str) -> None:
    p.add_argument("--sensor", help=f"sensor name, the key's last chunk (default: {sensor_default})")
    p.add_argument("--name", help="service name (default: gateway-KIND-SENSOR)")
    p.add_argument("--latency-ms", type=float, default=0.0,
                   help="device sources: subtracted from the host receive time (default: 0)")
    g = p.add_argument_group("synthetic")
    g.add_argument("--bvh", help="mocap clip, absolute or under the data folder's mocap/ "
                                 "(default: the demo's clip)")
    g.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"sensor noise seed; use the same for both gateways (default: {DEFAULT_SEED})")
    p.add_argument("--data", help="data folder (default: $FUSEPOSE_DATA or ../shared/data)")
    g = p.add_argument_group("replay")
    g.add_argument("--recording", metavar="REC",
                   help="recording to replay (realsense: a .bag or .db3 played through "
                        "librealsense, at its own resolution and intrinsics)")
    g.add_argument("--loop", action="store_true", help="replay again and again")
    g.add_argument("--speed", type=float, default=1.0, help="replay speed factor (default: 1)")
    g.add_argument("--start-at", type=float, metavar="UNIX_TIME",
                   help="when the first record plays (default: now); give several replaying "
                        "gateways the same value to keep their streams aligned")
    add_zenoh_args(p)


# --- building the source -------------------------------------------------------------

def _resolution(text: str | None, default: tuple[int, int]) -> tuple[int, int]:
    if text is None:
        return default
    w, sep, h = text.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0):
        raise SourceError(f"--resolution {text!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    return int(w), int(h)


def _rig(args, settings, imu=None):
    from common.sources.synthetic import live_rig
    data = config.data_dir(args.data)
    return live_rig(config.resolve_bvh(args.bvh or config.DEFAULT_CLIP, data), data, seed=args.seed,
                    settings=settings, imu=imu)


def _replay(args, kinds):
    from common.sources.replay import ReplaySource
    if not args.recording:
        raise SourceError("--source replay needs --recording REC")
    path = Path(args.recording)
    if not path.is_file():
        raise SourceError(f"recording {path} not found")
    return ReplaySource(path, kinds, loop=args.loop, speed=args.speed, start_at=args.start_at,
                        sensor=args.sensor, encoding=getattr(args, "encoding", None))


def depth_source(args) -> Source:
    from common.sources import depth
    if args.source == "replay":
        return _replay(args, ("depth", "truth"))
    if args.fps <= 0:
        raise SourceError(f"--fps must be > 0, got {args.fps}")
    if args.source == "synthetic":
        from common.camera import kinect_v1
        from common.sim.rig import RigSettings
        w, h = _resolution(args.resolution, (320, 240))
        try:
            kinect_v1(w, h)
        except ValueError as exc:
            raise SourceError(f"--resolution: {exc}") from None
        settings = RigSettings(fps=float(args.fps), width=w, height=h,
                               depth_sensor=args.sensor or "kinect0",
                               encoding=args.encoding or "u16+zlib")
        return depth.SyntheticDepth(_rig(args, settings))
    w, h = _resolution(args.resolution, (640, 480))
    settings = dict(sensor=args.sensor or f"{args.source}0", device=args.device, width=w,
                    height=h, fps=args.fps, encoding=args.encoding or "u16+zlib",
                    latency_s=args.latency_ms / 1e3)
    if args.source == "openni":
        if args.recording:
            raise SourceError("--recording with a camera source: only --source realsense "
                              "plays its own recordings (.bag, .db3)")
        return depth.OpenNIDepth(**settings)
    if args.recording and not Path(args.recording).is_file():
        raise SourceError(f"RealSense recording {args.recording} not found")
    return depth.RealSenseDepth(recording=args.recording, loop=args.loop, **settings)


def imu_source(args) -> Source:
    from common.sources import imu
    if args.source == "replay":
        return _replay(args, ("imu",))
    if args.source == "synthetic":
        from common.sensors import SensorModelError
        from common.sim.imu_model import ImuParams
        from common.sim.rig import RigSettings
        try:
            params = ImuParams(rate_hz=args.rate)
        except SensorModelError as exc:
            raise SourceError(f"--rate: {exc}") from None
        return imu.SyntheticImu(_rig(args, RigSettings(imu_sensor=args.sensor or "body0"), params))
    if args.source == "slimevr":
        from common.sources.slimevr_imu import SlimeVrImu, parse_assign
        if not 0 <= args.udp_port <= 65535:
            raise SourceError(f"--udp-port {args.udp_port}: a UDP port is 0..65535")
        return SlimeVrImu(host=args.udp_host, port=args.udp_port,
                          assign=parse_assign(args.assign), sensor=args.sensor or "body0",
                          latency_s=args.latency_ms / 1e3)
    if not args.port:
        raise SourceError(f"--source {args.source} needs --port DEV (e.g. /dev/ttyUSB0)")
    xs = args.source == "xsens"
    imu_map = imu.ImuMap.from_args(args.map, args.map_file, imu.xsens_key if xs else imu.text_key,
                                   imu.XSENS_DEFAULT_MAP if xs else imu.TEXT_DEFAULT_MAP)
    cls = imu.XsensImu if xs else imu.TextImu
    return cls(port=args.port, baud=args.baud, imu_map=imu_map, sensor=args.sensor or "body0",
               latency_s=args.latency_ms / 1e3)


# --- running ----------------------------------------------------------------------------

def silenced(payload: bytes, names: frozenset[str]) -> bytes:
    """An IMU bundle with the sensors ``names`` reported failed (``ok`` false)."""
    m = msgpack.unpackb(payload, raw=False)
    m["ok"] = [bool(ok) and name not in names for name, ok in zip(m["names"], m["ok"])]
    return msgpack.packb(m, use_bin_type=True)


class Gateway:
    """Pulls from a source, publishes, reconnects; ``info`` feeds the info reply.
    IMU sensors in ``drop`` are reported failed in every bundle (``--drop-sensor``)."""

    def __init__(self, source: Source, drop: frozenset[str] = frozenset()):
        self.source = source
        self.drop = drop
        self.published = Tally()
        self._rates: dict[str, RateMeter] = {}
        self._lock = threading.Lock()
        self.connected = True
        self.reconnects = 0
        self.last_error: str | None = None

    def info(self) -> dict:
        with self._lock:
            rates = {kind: round(meter.rate(), 3) for kind, meter in self._rates.items()}
        return {"source": self.source.kind, "connected": self.connected,
                "dropped_sensors": sorted(self.drop),
                "reconnects": self.reconnects, "last_error": self.last_error,
                "published": self.published.snapshot(), "rate_hz": rates,
                "device": self.source.stats()}

    def run(self, svc: Service) -> None:
        publishers: dict[str, object] = {}
        while svc.running:
            try:
                batch = self.source.read(svc.sleep)
            except DeviceLost as exc:
                if not self._recover(svc, exc):
                    return
                continue
            except SourceExhausted as exc:
                svc.stop(str(exc))
                return
            for out in batch:
                self._publish(svc, publishers, out)

    def _publish(self, svc: Service, publishers: dict, out: Outgoing) -> None:
        key = getattr(svc.keys, out.kind)(out.name)
        pub = publishers.get(key)
        if pub is None:
            pub = publishers[key] = svc.publisher(key)
            log.info("publishing %s", key)
        pub.put(silenced(out.payload, self.drop) if self.drop and out.kind == "imu"
                else out.payload)
        self.published.add(out.kind)
        with self._lock:
            meter = self._rates.get(out.kind)
            if meter is None:
                meter = self._rates[out.kind] = RateMeter()
        meter.tick()

    def _recover(self, svc: Service, exc: Exception) -> bool:
        """Close the lost device and reopen it with back-off; False if stopped first."""
        log.warning("%s lost: %s; reopening", self.source.kind, exc)
        self.connected, self.last_error = False, str(exc)
        self.source.close()
        delay = BACKOFF_FIRST_S
        while svc.sleep(delay):
            try:
                self.source.open()
            except (SourceUnavailable, DeviceLost) as err:
                self.last_error = str(err)
                delay = min(2 * delay, BACKOFF_MAX_S)
                continue
            self.connected = True
            self.reconnects += 1
            log.info("%s back after %d reconnect(s)", self.source.kind, self.reconnects)
            return True
        return False


def recording_facts(source: Source) -> dict:
    """What a recorder of this gateway's streams needs to track them offline
    (``fusepose record`` copies it into its meta, DESIGN §6): the actor skeleton
    of a synthetic or replayed source and a replay's frame rate.  A device
    source knows neither (the recorder then takes ``--actor``)."""
    if source.kind == "synthetic":
        return {"actor": source.rig.motion.skeleton.to_meta()}
    if source.kind != "replay":
        return {}
    from common.wire.recording import RecordingReader
    meta = RecordingReader(source.path).meta
    facts = {"actor": meta["actor"]} if "actor" in meta else {}
    fps = meta.get("fps")
    if "depth" in source.kinds and isinstance(fps, (int, float)) and not isinstance(fps, bool):
        facts["fps"] = float(fps) * source.speed
    return facts


def _service_name(args, source: Source) -> str:
    if args.name:
        return args.name
    sensor = source.describe().get("sensor") or args.source
    return f"gateway-{args.gateway}-{sensor}"


def _fail(args, exc: Exception, status: int) -> int:
    print(f"fusepose gateway {args.gateway}: {exc}", file=sys.stderr)
    return status


def main(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if args.sensor is not None:
            check_name("--sensor", args.sensor)
        source = (depth_source if args.gateway == "depth" else imu_source)(args)
        name = check_name("service name", _service_name(args, source))
        keys = Keys(args.prefix)
        zconfig = config_from_args(args)
    except (SourceError, DataError, FileNotFoundError, TransportError) as exc:
        return _fail(args, exc, EXIT_USAGE)
    try:
        source.open()
    except (SourceUnavailable, DeviceLost) as exc:
        source.close()
        return _fail(args, exc, EXIT_UNAVAILABLE)
    try:
        gateway = Gateway(source, frozenset(getattr(args, "drop_sensor", ())))
        with Service("gateway", name, zconfig, keys.prefix, info_fn=gateway.info,
                     summary={"gateway": args.gateway, **source.describe(),
                              **recording_facts(source)}) as svc:
            gateway.run(svc)
        log.info("gateway %s stopped: %s", name, svc.stop_reason)
        return 0
    except ServiceStopped:
        return 0
    except TransportError as exc:
        return _fail(args, exc, EXIT_USAGE)
    finally:
        source.close()


def _standalone(argv: list[str]) -> int:
    """``python -m services.gateway depth|imu ...`` (the same as ``fusepose gateway``)."""
    parser = argparse.ArgumentParser(prog="fusepose")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return main(parser.parse_args(["gateway", *argv]))


if __name__ == "__main__":
    sys.exit(_standalone(sys.argv[1:]))
