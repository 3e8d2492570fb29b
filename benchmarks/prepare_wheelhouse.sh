#!/usr/bin/env bash
# Build .wheelhouse/ for benchmarks/gpu_check.sh: everything a GPU machine with its own Python 3.12 + CUDA torch
# and NO package registry needs to run rbpose's GPU benchmarks. Run it here (with a registry), then carry
# `.wheelhouse` to the GPU machine (git-ignored; the device tool's carry limit is 64 MiB for the working tree and
# the carried paths together, so this script fails above MAX_MB).
#
#   .wheelhouse/*.whl       cp312 manylinux x86_64 wheels of rbpose's dependencies except torch, at the versions of
#                           ./.venv (tested here). The big ones the GPU image already has (numpy, scipy,
#                           opencv-python-headless, matplotlib) are left out unless --full is given.
#   .wheelhouse/gl/*.deb    libEGL / libOpenGL (glvnd) packages, unpacked by gpu_check.sh when the machine lacks them.
#   .wheelhouse/assets/ycb  the mesh and texture of the benchmarked object (bench gpu renders one frame of it).
#
# Usage: benchmarks/prepare_wheelhouse.sh [--full] [--object 006_mustard_bottle]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=.wheelhouse
OBJECT=006_mustard_bottle
FULL=0
MAX_MB=${MAX_MB:-40}   # leaves room for the working tree (models/ included) under the 64 MiB carry limit
while [ $# -gt 0 ]; do
  case "$1" in
    --full) FULL=1 ;;
    --object) OBJECT=$2; shift ;;
    -h|--help) sed -n 2,14p "$0"; exit 0 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
PY=.venv/bin/python
[ -x "$PY" ] || { echo "run ./install.sh first (needs .venv for the pinned versions)" >&2; exit 1; }

# Small dependencies (always), then the big ones the GPU image already holds (only with --full).
SMALL="eclipse-zenoh msgpack PyOpenGL trimesh freetype-py pyglet pyrender PyYAML psutil tqdm six networkx imageio pillow"
BIG="numpy scipy opencv-python-headless matplotlib"
# setuptools builds the editable rbpose there (`license = "Apache-2.0"` needs setuptools >= 77; a Python 3.11 venv
# bundles 65).
NAMES="$SMALL setuptools"
[ "$FULL" = 1 ] && NAMES="$NAMES $BIG"

specs=""
for n in $NAMES; do
  v=$("$PY" -c "import importlib.metadata as m, sys; print(m.version(sys.argv[1]))" "$n")
  specs="$specs $n==$v"
done
mkdir -p "$OUT"
echo "==> pip download (cp312, manylinux x86_64, no deps):$specs"
# --no-deps: the list above is complete (pyproject.toml's dependencies minus torch); torch's own needs come with
# the machine's CUDA torch. pip matches manylinux_2_N tags exactly, so several are named.
"$PY" -m pip download -q --disable-pip-version-check --no-deps --only-binary=:all: \
  --python-version 3.12 --implementation cp --abi cp312 --abi abi3 --abi none \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_34_x86_64 --platform manylinux1_x86_64 \
  --platform any -d "$OUT" $specs

echo "==> libEGL / libOpenGL packages (amd64) into $OUT/gl"
mkdir -p "$OUT/gl" /tmp/rbpose-apt-amd64/partial
if ! ls "$OUT"/gl/libegl1_*.deb >/dev/null 2>&1; then
  o="-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/rbpose-apt-amd64"
  apt-get $o update -qq
  (cd "$OUT/gl" && apt-get $o download libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
fi

echo "==> assets of $OBJECT into $OUT/assets"
mesh=assets/ycb/meshes/$OBJECT.msh
tex=assets/ycb/textures/$OBJECT.png
[ -f "$mesh" ] && [ -f "$tex" ] || { echo "missing $mesh / $tex: run .venv/bin/rbpose assets fetch" >&2; exit 1; }
mkdir -p "$OUT/assets/ycb/meshes" "$OUT/assets/ycb/textures"
cp "$mesh" "$OUT/assets/ycb/meshes/"
cp "$tex" "$OUT/assets/ycb/textures/"

# One version of each package, or pip stops the whole install.
dups=$(ls "$OUT"/*.whl | xargs -n1 basename | sed -E 's/-[0-9].*//' | tr 'A-Z-' 'a-z_' | sort | uniq -d)
[ -z "$dups" ] || { echo "several versions of: $dups (delete the old wheels from $OUT)" >&2; exit 1; }

mb=$(du -sm "$OUT" | cut -f1)
tree_kb=$( (git ls-files; git ls-files --others --exclude-standard) | sort -u | tr '\n' '\0' \
  | du -ck --files0-from=- 2>/dev/null | tail -1 | cut -f1)
echo "==> $OUT: ${mb} MiB ($(ls "$OUT"/*.whl | wc -l) wheels); working tree that travels: $((tree_kb / 1024)) MiB"
if [ "$mb" -gt "$MAX_MB" ] || [ $((mb + tree_kb / 1024)) -ge 64 ]; then
  echo "too big for the 64 MiB carry limit: drop --full or some wheels" >&2
  exit 1
fi
