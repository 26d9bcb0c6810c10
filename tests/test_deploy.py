"""deploy/: the zenoh configs load and work, the systemd units hold what a
fusepose service needs (and pass ``systemd-analyze verify`` where systemd is
installed), the env files agree with the units, install.sh is idempotent."""
from __future__ import annotations

import argparse
import itertools
import json
import os
import shlex
import shutil
import signal
import subprocess
from pathlib import Path

import pytest
import zenoh

from common.net.transport import Keys, add_zenoh_args, config_from_args, describe_config, free_port
from services import router
from test_router import MILESTONE, Child, HANG_BOUND_S, stats_of, unique_prefix, until

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
ZENOH_DIR, SYSTEMD_DIR = DEPLOY / "zenoh", DEPLOY / "systemd"
ENV_DIR = SYSTEMD_DIR / "env"
INSTALL = DEPLOY / "install.sh"
EXE = "/opt/fusepose/venv/bin/fusepose"
# unit -> the fusepose command it runs (DESIGN §7) and its own env file
UNITS = {"fusepose-router.service": ("router", "router.env"),
         "fusepose-tracker.service": ("tracker", "tracker.env"),
         "fusepose-gateway@.service": ("gateway %i", "gateway-%i.env")}
GATEWAYS = ("depth", "imu")


def get(config, key):
    return json.loads(config.get_json(key))


def zenoh_args(argv):
    return add_zenoh_args(argparse.ArgumentParser()).parse_args(argv)


# --- zenoh configs --------------------------------------------------------------------------

def test_every_shipped_config_is_tested():
    assert sorted(p.name for p in ZENOH_DIR.glob("*.json5")) == [
        "client.json5", "lan-peers.json5", "router.json5",
        "secure-client.json5", "secure-router.json5",   # tested in tests/test_secure.py
        "single-host.json5"]


@pytest.mark.parametrize("name, mode, multicast", [
    ("single-host.json5", "peer", False), ("lan-peers.json5", "peer", True),
    ("router.json5", "router", False), ("client.json5", "client", False)])
def test_configs_load_with_zenoh(name, mode, multicast):
    config = zenoh.Config.from_file(str(ZENOH_DIR / name))
    assert get(config, "mode") == mode
    assert get(config, "scouting/multicast/enabled") is multicast
    summary = describe_config(config_from_args(zenoh_args(["--config", str(ZENOH_DIR / name)])))
    assert summary["mode"] == mode and summary["multicast_scouting"] is multicast


def test_topology_specifics():
    single = zenoh.Config.from_file(str(ZENOH_DIR / "single-host.json5"))
    assert get(single, "listen/endpoints") == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:0"]
    assert get(single, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(single, "listen/exit_on_failure") is False      # a second process is no error
    lan = zenoh.Config.from_file(str(ZENOH_DIR / "lan-peers.json5"))
    assert get(lan, "scouting/multicast/address") == "224.0.0.224:7446"
    routed = zenoh.Config.from_file(str(ZENOH_DIR / "router.json5"))
    assert get(routed, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    client = zenoh.Config.from_file(str(ZENOH_DIR / "client.json5"))
    assert get(client, "connect/timeout_ms") == -1
    assert get(client, "connect/endpoints") == ["tcp/fusepose-router:7447"]


def single_host_config(tmp_path, port: int) -> Path:
    """single-host.json5 with its well-known port replaced by ``port``."""
    text = (ZENOH_DIR / "single-host.json5").read_text()
    assert text.count("127.0.0.1:7447") == 2
    path = tmp_path / "single-host.json5"
    path.write_text(text.replace("127.0.0.1:7447", f"127.0.0.1:{port}"))
    return path


def test_single_host_peers_mesh_and_survive_the_port_holder(tmp_path):
    """Every process with the same file; the first holds the port; after it
    leaves the others go on, and a newcomer takes the port over."""
    prefix = unique_prefix()
    keys = Keys(prefix)
    argv = ["--config", str(single_host_config(tmp_path, free_port())), "--prefix", prefix]
    first = Child("sub", "first", *argv)
    children = [first]
    try:
        assert first.wait_line("test-sub first up"), first.stderr
        children += [Child("pub", "pub0", *argv), Child("sub", "second", *argv)]
        with zenoh.open(config_from_args(zenoh_args(argv))) as session:
            for name in ("first", "second"):
                assert until(lambda: stats_of(session, keys, name).get("got", 0) >= 20), \
                    [c.stderr for c in children]
            before = stats_of(session, keys, "second")["got"]
            assert first.stop(signal.SIGTERM)[0] == 0, first.stderr
            assert until(lambda: stats_of(session, keys, "second").get("got", 0) >= before + 20)
            children.append(Child("sub", "late", *argv))
            assert until(lambda: stats_of(session, keys, "late").get("got", 0) >= 20,
                         timeout=HANG_BOUND_S * 2), children[-1].stderr
        for child in children[1:]:
            assert child.stop(signal.SIGTERM)[0] == 0, child.stderr
    finally:
        for child in children:
            child.kill()


_netns = itertools.count()


def _ip(*argv: str) -> None:
    subprocess.run(["ip", *argv], check=True, capture_output=True, timeout=10)


@pytest.fixture
def two_hosts():
    """Two network namespaces joined by a veth pair that carries multicast: a
    LAN of two "hosts" on this machine.  Yields the namespace names."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for network namespaces")
    base = f"fpd{os.getpid()}n{next(_netns)}"
    hosts = [f"{base}a", f"{base}b"]
    try:
        for ns in hosts:
            _ip("netns", "add", ns)
        _ip("link", "add", f"{base}x", "type", "veth", "peer", "name", f"{base}y")
        for ns, dev, addr in zip(hosts, (f"{base}x", f"{base}y"), ("10.77.0.1", "10.77.0.2")):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)   # no default route here
    except subprocess.CalledProcessError as exc:
        for ns in hosts:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        pytest.skip(f"network namespaces unavailable: {exc.stderr.strip()}")
    try:
        yield hosts
    finally:
        for ns in hosts:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)   # takes the veth


def test_lan_peers_find_each_other_by_multicast(two_hosts):
    """lan-peers.json5 unchanged: no address anywhere, scouting finds the peer."""
    prefix = unique_prefix()
    argv = ["--config", str(ZENOH_DIR / "lan-peers.json5"), "--prefix", prefix]
    sub = Child("sub", "sub0", *argv, launcher=("ip", "netns", "exec", two_hosts[1]))
    pub = Child("pub", "pub0", *argv, launcher=("ip", "netns", "exec", two_hosts[0]))
    try:
        assert sub.wait_line(f"sub0 got {MILESTONE} messages", timeout=HANG_BOUND_S * 2), \
            (sub.stderr, pub.stderr)
        code, out = sub.stop(signal.SIGTERM)
        assert code == 0 and json.loads(out)["in_order"], sub.stderr
        assert pub.stop(signal.SIGTERM)[0] == 0, pub.stderr
    finally:
        pub.kill()
        sub.kill()


# --- systemd units ----------------------------------------------------------------------------

def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """A unit file as {section: [(key, value), ...]} (keys may repeat)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
        elif "=" in line and current is not None:
            key, value = line.split("=", 1)
            current.append((key.strip(), value.strip()))
        else:
            raise ValueError(f"{path.name}:{number}: not a section or KEY=VALUE: {line!r}")
    return sections


def values(unit, section, key) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def parse_env(path: Path) -> dict[str, str]:
    env = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, sep, value = line.partition("=")
            assert sep, f"{path.name}: {line!r} is not KEY=VALUE"
            env[key.strip()] = value.strip()
    return env


def env_files(unit_name: str, instance: str) -> list[Path]:
    """The deploy/ env files a unit reads, in order (the later one wins)."""
    unit = parse_unit(SYSTEMD_DIR / unit_name)
    paths = [v.replace("%i", instance) for v in values(unit, "Service", "EnvironmentFile")]
    assert all(p.startswith("/etc/fusepose/") for p in paths), paths
    return [ENV_DIR / Path(p).name for p in paths]


def test_every_shipped_unit_is_tested():
    assert sorted(p.name for p in SYSTEMD_DIR.glob("*.service")) == sorted(UNITS)


@pytest.mark.parametrize("unit_name", sorted(UNITS))
def test_units_hold_the_required_keys(unit_name):
    unit = parse_unit(SYSTEMD_DIR / unit_name)
    command, own_env = UNITS[unit_name]
    service = dict(unit["Service"])
    assert values(unit, "Unit", "Description")
    assert service["ExecStart"].startswith(f"{EXE} {command} ")
    assert service["Restart"] == "on-failure"
    assert service["User"] == "fusepose" and service["Group"] == "fusepose"
    assert values(unit, "Service", "EnvironmentFile") == [
        "/etc/fusepose/fusepose.env", f"/etc/fusepose/{own_env}"]
    assert service["NoNewPrivileges"] == "yes" and service["ProtectSystem"] == "strict"
    assert "MemoryDenyWriteExecute" not in service          # numba's JIT needs it off
    assert values(unit, "Install", "WantedBy") == ["multi-user.target"]
    if unit_name != "fusepose-router.service":               # these write the cache
        assert service["ReadWritePaths"] == "/var/cache/fusepose"
        env = " ".join(values(unit, "Service", "Environment"))
        assert "NUMBA_CACHE_DIR=/var/cache/fusepose/" in env
        assert "FUSEPOSE_CACHE=/var/cache/fusepose" in env


def test_the_gateway_template_reaches_the_serial_port():
    unit = parse_unit(SYSTEMD_DIR / "fusepose-gateway@.service")
    assert "dialout" in values(unit, "Service", "SupplementaryGroups")[0].split()
    assert "PrivateDevices" not in dict(unit["Service"])     # it opens real devices


def test_sysusers_declares_the_service_user():
    lines = [ln.split() for ln in (SYSTEMD_DIR / "fusepose.sysusers").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    assert [ln[:2] for ln in lines] == [["u", "fusepose"]]


@pytest.mark.parametrize("unit_name, instance", [
    ("fusepose-router.service", ""), ("fusepose-tracker.service", ""),
    *[("fusepose-gateway@.service", g) for g in GATEWAYS]])
def test_env_files_define_what_the_unit_uses(unit_name, instance):
    """Every $VAR of ExecStart is set, and ZENOH_OPTS parse into a config with
    the shipped zenoh files standing in for /etc/fusepose/zenoh/."""
    env: dict[str, str] = {}
    for path in env_files(unit_name, instance):
        assert path.is_file(), f"{unit_name} reads {path.name}, which deploy/ lacks"
        env.update(parse_env(path))
    exec_start = dict(parse_unit(SYSTEMD_DIR / unit_name)["Service"])["ExecStart"]
    used = [w[1:] for w in exec_start.split() if w.startswith("$")]
    assert used and all(name in env for name in used), (used, sorted(env))
    argv = shlex.split(env["ZENOH_OPTS"].replace("/etc/fusepose/zenoh/", f"{ZENOH_DIR}/"))
    args = zenoh_args(argv)
    assert Path(args.zenoh_config).is_file() and args.prefix == "fusepose"
    config_from_args(args)


@pytest.mark.parametrize("unit_name, instance", [
    ("fusepose-router.service", ""), ("fusepose-tracker.service", ""),
    *[("fusepose-gateway@.service", g) for g in GATEWAYS]])
def test_the_command_line_of_the_unit_parses(unit_name, instance):
    """ExecStart with the shipped env files, parsed by the command's own
    ``services.<command>.add_parser`` (skipped while that command is missing)."""
    env: dict[str, str] = {}
    for path in env_files(unit_name, instance):
        env.update(parse_env(path))
    words = dict(parse_unit(SYSTEMD_DIR / unit_name)["Service"])["ExecStart"].split()[1:]
    argv = []
    for word in words:
        word = word.replace("%i", instance)
        argv += shlex.split(env[word[1:]]) if word.startswith("$") else [word]
    module = pytest.importorskip(f"services.{argv[0]}",
                                 reason=f"fusepose {argv[0]} is not written yet")
    if not hasattr(module, "add_parser"):
        pytest.skip(f"services.{argv[0]} has no add_parser yet")
    parser = argparse.ArgumentParser(prog="fusepose")
    module.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args([a.replace("/etc/fusepose/zenoh/", f"{ZENOH_DIR}/") for a in argv])
    assert args.prefix == "fusepose" and Path(args.zenoh_config).is_file()
    if unit_name == "fusepose-router.service":
        assert get(router.router_config(args), "mode") == "router"


def verify_problems(root: Path, unit: str) -> list[str]:
    """``systemd-analyze verify`` of ``unit`` installed under ``root``: its
    complaints about fusepose units (the host's own units may add noise)."""
    done = subprocess.run(["systemd-analyze", "verify", f"--root={root}", unit],
                          capture_output=True, text=True, timeout=60)
    lines = [ln for ln in (done.stdout + done.stderr).splitlines() if "fusepose-" in ln]
    return lines + ([f"exit status {done.returncode}"] if done.returncode else [])


@pytest.fixture
def unit_root(tmp_path) -> Path:
    """A root with the units under etc/systemd/system, the host's system units
    (targets) and a stand-in for the installed fusepose command."""
    root = tmp_path / "root"
    (root / "etc/systemd/system").mkdir(parents=True)
    for unit in UNITS:
        shutil.copy(SYSTEMD_DIR / unit, root / "etc/systemd/system" / unit)
    (root / "usr/lib/systemd").mkdir(parents=True)
    (root / "usr/lib/systemd/system").symlink_to("/usr/lib/systemd/system")
    exe = root / EXE.lstrip("/")
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    return root


needs_systemd_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None or not Path("/usr/lib/systemd/system").is_dir(),
    reason="systemd-analyze (Debian package systemd) is not installed")


@needs_systemd_analyze
@pytest.mark.parametrize("unit", ["fusepose-router.service", "fusepose-tracker.service",
                                  *[f"fusepose-gateway@{g}.service" for g in GATEWAYS]])
def test_systemd_analyze_verify(unit_root, unit):
    assert verify_problems(unit_root, unit) == []


@needs_systemd_analyze
def test_systemd_analyze_verify_catches_mistakes(unit_root):
    path = unit_root / "etc/systemd/system/fusepose-tracker.service"
    path.write_text(path.read_text().replace("ProtectSystem=strict", "ProtectSystm=strict"))
    assert any("ProtectSystm" in p for p in verify_problems(unit_root, path.name))
    (unit_root / EXE.lstrip("/")).unlink()
    assert any("not executable" in p
               for p in verify_problems(unit_root, "fusepose-router.service"))


# --- install.sh -----------------------------------------------------------------------------

def install(*argv: str) -> str:
    done = subprocess.run(["bash", str(INSTALL), *argv], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_install_dry_run_changes_nothing(tmp_path):
    out = install("--root", str(tmp_path), "--dry-run")
    assert list(tmp_path.iterdir()) == []
    assert "-m venv" in out and "pip install" in out
    assert "install    /etc/systemd/system/fusepose-tracker.service" in out
    assert "install    /etc/fusepose/gateway-imu.env" in out


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None,
                    reason="install.sh --root creates the user with systemd-sysusers")
def test_install_into_a_root_is_idempotent_and_keeps_edits(tmp_path):
    root = tmp_path / "root"
    install("--root", str(root), "--no-venv", "--prefix", "/srv/fp")
    unit = (root / "etc/systemd/system/fusepose-tracker.service").read_text()
    assert "ExecStart=/srv/fp/venv/bin/fusepose tracker " in unit
    assert "FUSEPOSE_DATA=/srv/fp/data" in (root / "etc/fusepose/fusepose.env").read_text()
    assert any(ln.startswith("fusepose:") for ln in (root / "etc/passwd").read_text().splitlines())
    assert (root / "var/cache/fusepose").is_dir()
    for name in (p.name for p in ZENOH_DIR.glob("*.json5")):
        assert (root / "etc/fusepose/zenoh" / name).is_file()
    for name in (p.name for p in ENV_DIR.glob("*.env")):
        assert (root / "etc/fusepose" / name).is_file()

    first = tree(root)
    again = install("--root", str(root), "--no-venv", "--prefix", "/srv/fp")
    assert tree(root) == first
    assert "install    " not in again and "unchanged  /etc/fusepose/tracker.env" in again

    edited = root / "etc/fusepose/tracker.env"
    edited.write_text(edited.read_text() + "FUSEPOSE_OPTS=--name trk1\n")
    out = install("--root", str(root), "--no-venv", "--prefix", "/srv/fp")
    assert "kept       /etc/fusepose/tracker.env" in out
    assert edited.read_text().endswith("--name trk1\n")
    assert (root / "etc/fusepose/tracker.env.dist").read_bytes() == (
        ENV_DIR / "tracker.env").read_bytes()


def test_install_refuses_bad_options(tmp_path):
    done = subprocess.run(["bash", str(INSTALL), "--prefix", "relative"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "absolute path" in done.stderr
    done = subprocess.run(["bash", str(INSTALL), "--frobnicate"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "unknown option" in done.stderr
