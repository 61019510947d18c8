#!/usr/bin/env bash
# Set up harvestd in ./.venv on a Debian/Ubuntu machine with Python >= 3.10.
#   bash scripts/setup.sh          the service and the simulator
#   bash scripts/setup.sh --dev    also what the tests need (ur-rtde, pyserial, pyrealsense2, depthai, pytest, ruff)
# System libraries that the wheels link against (Open3D: EGL/GL/X11/udev/usb/gomp;
# pyrealsense2: libusb-1.0) are installed with apt-get when missing (as root or via sudo).
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
for arg in "$@"; do
  case "$arg" in
    --dev) extras="[dev]" ;;
    -h|--help) sed -n '2,6p' "$0"; exit 0 ;;
    *) echo "setup.sh: unknown option $arg (use --dev or nothing)" >&2; exit 2 ;;
  esac
done

PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
  echo "setup.sh: harvestd needs Python >= 3.10 (found: $("$PY" --version 2>&1 || echo none))" >&2
  exit 1
fi

apt_install() {
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  if ! command -v apt-get >/dev/null; then
    echo "setup.sh: please install these system packages: $*" >&2
    return 1
  fi
  echo "setup.sh: installing system packages: $*"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

# library soname -> Debian package
need=()
while read -r lib pkg; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || need+=("$pkg")
done <<'LIBS'
libEGL.so.1 libegl1
libGL.so.1 libgl1
libX11.so.6 libx11-6
libudev.so.1 libudev1
libusb-1.0.so.0 libusb-1.0-0
libgomp.so.1 libgomp1
LIBS
pyver=$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
if ! "$PY" -c 'import ensurepip, venv' 2>/dev/null; then
  need+=("python3-venv" "python${pyver}-venv")
fi
if [ ${#need[@]} -gt 0 ]; then
  apt_install "${need[@]}"
fi

if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".${extras}"
echo "setup.sh: ready (.venv/bin/harvestd --help)"
