#!/usr/bin/env bash
# One-time set-up of a fresh machine: Debian packages, a virtual environment with the CPU build of
# torch 2.13.0, intertrack (editable) with its dev tools, Anny's caches and the mediapipe tool
# environment of `intertrack prepare`. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
# Debian packages: OSMesa for offscreen rendering; SweetHome3D's furniture (real object meshes);
# assimp's test models (the CMU motion-capture BVH files behind the packaged mocap, for rebuilding it);
# Blender's data files (its CC0 HDRI panoramas light the synthetic scenes)
APT_PACKAGES=${APT_PACKAGES:-libosmesa6 sweethome3d-furniture assimp-testmodels blender-data}
# `make test` adds Chromium and opencv-doc (APT_EXTRA): the interactive prepare page is tested in a real
# headless browser, and the box segmentation on OpenCV's real sample photos
APT_PACKAGES="$APT_PACKAGES ${APT_EXTRA:-}"

missing=()
for p in $APT_PACKAGES; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
fi

stamp="$VENV/.intertrack-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  [ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  # exactly this torch: the CPU wheel on disk (anything else pulls multi-GB CUDA builds)
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
  "$VENV/bin/python" -m pip install -q -e ".[dev,video,ray,dinov2]"
  touch "$stamp"
fi
# Anny builds its model data on first use (about a minute, once per machine)
"$VENV/bin/intertrack" setup-body
# `intertrack prepare`'s person masks: mediapipe 0.10.21 (numpy<2) in its own environment under the
# user cache (about 420 MB, 25-40 s from PyPI, once per machine; a no-op when present)
"$VENV/bin/intertrack" prepare --setup
