#!/usr/bin/env bash
# Installs everything the project needs on a fresh Debian/Ubuntu machine:
# system libraries (Open3D needs libusb-1.0-0; the gmsh wheel links libGL,
# libGLU and X11 client libraries that it does not carry; the hardware-mode
# tests make a private network namespace with util-linux's unshare and
# iproute2's ip), a virtual environment in .venv, and the package with its
# test extras.
set -euo pipefail
cd "$(dirname "$0")"

PKGS="iproute2 util-linux libusb-1.0-0 libgomp1 libgl1 libglu1-mesa libx11-6 libxext6 libxrender1 libxcursor1 libxfixes3 libxft2 libxinerama1 libfontconfig1"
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

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
"$PY" -c 'import sys; assert sys.version_info[:2] == (3, 11), f"Python 3.11 needed, found {sys.version}"'
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# cv2 comes from opencv-contrib (skeleton thinning); the plain wheel ships the same cv2 files
.venv/bin/python -m pip uninstall -q -y opencv-python-headless opencv-python >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -e ".[test]"
.venv/bin/python -c "import pydrake.all, open3d, gmsh, cv2, shaping; cv2.ximgproc.thinning; print('shaping: environment ready')"
