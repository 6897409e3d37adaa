#!/usr/bin/env bash
# Installs everything the project needs on a fresh Debian/Ubuntu machine:
# system libraries (Open3D needs libusb-1.0-0; the gmsh wheel links libGL,
# libGLU and X11 client libraries that it does not carry; the hardware-mode
# tests make a private network namespace with util-linux's unshare and
# iproute2's ip; the browser tests drive Debian's chromium), a virtual
# environment in .venv, and the package with its test extras.
#
# Python: $PYTHON if set (a command, or a version: PYTHON=3.11), else the
# first of 3.12, 3.13 and 3.11 found on PATH or under pyenv (3.12 first:
# Drake's main platform, Ubuntu 24.04's Python). On
# 3.12+ pip takes Drake 1.58, on 3.11 Drake 1.51 (the newest wheel there).
# An existing .venv of another Python is made again.
set -euo pipefail
cd "$(dirname "$0")"

PKGS="chromium iproute2 util-linux libusb-1.0-0 libgomp1 libgl1 libglu1-mesa libx11-6 libxext6 libxrender1 libxcursor1 libxfixes3 libxft2 libxinerama1 libfontconfig1"
missing=""
for p in $PKGS; do
  dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"
done
if [ -n "$missing" ]; then
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends $missing
fi

# find_python V: a runnable python V on PATH, else pyenv's newest V.x (pyenv's
# shims answer `command -v` for every installed version but run only the
# selected ones)
find_python() {
  local v="$1" cand
  if "python$v" -c 'pass' >/dev/null 2>&1; then command -v "python$v"; return 0; fi
  for cand in $(ls -d "${PYENV_ROOT:-$HOME/.pyenv}/versions/$v".* 2>/dev/null | sort -V -r); do
    if [ -x "$cand/bin/python$v" ]; then echo "$cand/bin/python$v"; return 0; fi
  done
  return 1
}
PY="${PYTHON:-}"
case "$PY" in
  3.1[123]) PY=$(find_python "$PY") || { echo "setup.sh: Python $PYTHON not found" >&2; exit 2; } ;;
esac
if [ -z "$PY" ]; then
  for v in 3.12 3.13 3.11; do
    PY=$(find_python "$v") && break
  done
fi
[ -n "$PY" ] || { echo "setup.sh: Python 3.11, 3.12 or 3.13 needed; none found (set PYTHON=...)" >&2; exit 2; }
"$PY" -c 'import sys; assert (3, 11) <= sys.version_info[:2] <= (3, 13), f"Python 3.11 to 3.13 needed, {sys.executable} is {sys.version}"'
want=$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
drake_for=$("$PY" -c 'import sys; print("1.58" if sys.version_info >= (3, 12) else "1.51")')
echo "setup.sh: Python $want ($PY), so Drake $drake_for"
if [ -x .venv/bin/python ]; then
  have=$(.venv/bin/python -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null || echo none)
  if [ "$have" != "$want" ]; then
    echo "setup.sh: .venv has Python $have, making it again with $want"
    rm -rf .venv
  fi
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# cv2 comes from opencv-contrib (skeleton thinning); the plain wheel ships the same cv2 files
.venv/bin/python -m pip uninstall -q -y opencv-python-headless opencv-python >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -e ".[test]"
.venv/bin/python -c "import sys, pydrake.all, open3d, gmsh, cv2, shaping; cv2.ximgproc.thinning
from importlib.metadata import version
print(f'shaping: environment ready (Python {sys.version.split()[0]}, Drake {version(\"drake\")}, Open3D {version(\"open3d\")})')"
