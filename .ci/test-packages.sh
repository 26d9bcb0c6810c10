#!/usr/bin/env bash
# The system packages (Debian) the test suite needs, installed when missing; run by
# `make test` before pytest.  Nothing is done or printed when every one is there;
# `apt-get update` runs only when something has to be installed.
set -euo pipefail

have() { command -v "$1" >/dev/null 2>&1; }
missing=()
# tests/test_viewer.py: the viewer in a headless Chromium (playwright drives /usr/bin/chromium).
[ -x /usr/bin/chromium ] || missing+=(chromium)
# tests/test_multihost.py: gateways on a host with a skewed clock (libfaketime).
compgen -G "/usr/lib/*/faketime/libfaketime.so.1" >/dev/null || missing+=(faketime)
# tests/test_multihost.py, tests/test_deploy.py: "hosts" as network namespaces.
have ip || missing+=(iproute2)
have sysctl || missing+=(procps)
# tests/test_deploy.py: systemd-analyze verify of the units; install.sh --root's systemd-sysusers.
{ have systemd-analyze && have systemd-sysusers && [ -d /usr/lib/systemd/system ]; } \
    || missing+=(systemd)
# tests/test_secure.py: deploy/tls/make-certs.sh and the checks of the certificates it makes.
have openssl || missing+=(openssl)
# tests/test_realsense.py: pyrealsense2 (librealsense) loads libusb-1.0.
compgen -G "/usr/lib/*/libusb-1.0.so.0" >/dev/null || missing+=(libusb-1.0-0)

[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ] || ! have apt-get; then
    echo "make test: missing Debian packages ${missing[*]} (install them as root);" \
         "the tests that need them are skipped or fail" >&2
    exit 0
fi
echo "make test: installing ${missing[*]}" >&2
log=$(mktemp)
trap 'rm -f "$log"' EXIT
export DEBIAN_FRONTEND=noninteractive
if ! { apt-get update -qq && apt-get install -y -qq "${missing[@]}"; } >"$log" 2>&1; then
    cat "$log" >&2
    exit 1
fi
