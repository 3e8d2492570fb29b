#!/usr/bin/env bash
# Build .wheelhouse/ for benchmarks/gpu_check.sh: what a GPU machine with its own Python 3.12 + CUDA torch and NO
# package registry lacks to run rbpose's GPU benchmarks. Run it here (with a registry), then carry `.wheelhouse`
# (git-ignored) to the GPU machine. Everything that travels (the tracked tree, untracked files git does not ignore,
# and .wheelhouse) must stay within MAX_MIB (default 60; the device tool's limit is 64 MiB): above it the script
# stops with a message saying what is big.
#
#   .wheelhouse/*.whl       cp312 manylinux x86_64 (or pure Python) wheels, no dependencies, at the versions of
#                           ./.venv (tested here), of what the GPU image does not hold: eclipse-zenoh msgpack PyOpenGL
#                           trimesh freetype-py pyglet pyrender (17.2 MiB). numpy, scipy, opencv-python-headless,
#                           matplotlib, pillow, networkx, PyYAML, psutil, tqdm, six and imageio are already there.
#                           No setuptools: gpu_check.sh puts src/ on the path with a .pth file instead of building.
#   .wheelhouse/gl/*.deb    glvnd's libEGL / libOpenGL / libGLdispatch / libGLESv2 (Debian amd64, apt-get download),
#                           unpacked by gpu_check.sh into its venv when the machine lacks libEGL.so.1 or
#                           libOpenGL.so.0 (the NVIDIA driver brings the vendor part, libEGL_nvidia).
#   .wheelhouse/assets/ycb  the mesh and texture of the benchmarked object (bench gpu renders one frame of it).
#
# Repeated runs reuse what .wheelhouse already holds (no registry needed then) and delete what is no longer wanted
# (other versions, packages dropped from the list). Exit status: 0 ready; 1 too big or something missing here;
# 2 bad arguments; 3 the package registry (pip) or the Debian mirror (apt-get) could not be reached.
#
# Usage: benchmarks/prepare_wheelhouse.sh [--object 006_mustard_bottle] [--out .wheelhouse]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=.wheelhouse
OBJECT=006_mustard_bottle
MAX_MIB=${MAX_MIB:-60}
while [ $# -gt 0 ]; do
  case "$1" in
    --object) OBJECT=$2; shift ;;
    --out) OUT=$2; shift ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
PY=.venv/bin/python
[ -x "$PY" ] || { echo "run ./install.sh first (needs .venv for the pinned versions)" >&2; exit 1; }
NAMES="eclipse-zenoh msgpack PyOpenGL trimesh freetype-py pyglet pyrender"
GL_PACKAGES="libglvnd0 libegl1 libopengl0 libgles2"
mkdir -p "$OUT/gl"

# 1. Wheels: name==version of each (from .venv); those not yet in $OUT are downloaded, other wheels deleted.
specs=$("$PY" -c "import importlib.metadata as m, sys; print(' '.join(f'{n}=={m.version(n)}' for n in sys.argv[1:]))" \
  $NAMES)
missing=$("$PY" - "$OUT" $specs <<'EOF'
import re, sys
from pathlib import Path
out, specs = Path(sys.argv[1]), sys.argv[2:]
norm = lambda s: re.sub(r"[-_.]+", "_", s).lower()
wanted = {(norm(n), v) for n, v in (s.split("==") for s in specs)}
have = set()
for whl in out.glob("*.whl"):
    name, version, *tags = whl.name[:-4].split("-")
    pys, abi, plat = tags[-3].split("."), tags[-2], tags[-1]
    # a wheel Python 3.12 on x86_64 Linux installs: cp312, abi3 of an older CPython 3, or pure Python 3
    fits = ("cp312" in pys or any(x.startswith("py3") for x in pys)
            or (abi == "abi3" and any(re.fullmatch(r"cp3(\d+)", x) and int(x[3:]) <= 12 for x in pys))) \
        and abi in ("cp312", "abi3", "none") and ("x86_64" in plat or plat == "any")
    if (norm(name), version) in wanted and fits and (norm(name), version) not in have:
        have.add((norm(name), version))
    else:
        print(f"==> deleting {whl.name} (not wanted)", file=sys.stderr)
        whl.unlink()
print(" ".join(s for s in specs if (norm(s.split("==")[0]), s.split("==")[1]) not in have))
EOF
)
if [ -n "$missing" ]; then
  echo "==> pip download (cp312, manylinux x86_64, no deps): $missing"
  # --no-deps: the list above is complete; torch's own needs come with the machine's CUDA torch. pip matches
  # manylinux_2_N tags exactly, so several are named.
  # shellcheck disable=SC2086
  if ! "$PY" -m pip download -q --disable-pip-version-check --no-deps --only-binary=:all: \
      --python-version 3.12 --implementation cp --abi cp312 --abi abi3 --abi none \
      --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_27_x86_64 \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_34_x86_64 --platform manylinux1_x86_64 \
      --platform any -d "$OUT" $missing; then
    echo "REGISTRY UNREACHABLE: pip download of $missing failed (no package registry?)" >&2
    exit 3
  fi
else
  echo "==> wheels: all $(echo $NAMES | wc -w) already in $OUT"
fi

# 2. glvnd packages (amd64): those missing are fetched with apt-get download (own lists, the system's untouched).
need=""
for p in $GL_PACKAGES; do
  ls "$OUT/gl/${p}_"*_amd64.deb >/dev/null 2>&1 || need="$need $p"
done
for f in "$OUT"/gl/*.deb; do
  [ -e "$f" ] || continue
  case " $GL_PACKAGES " in *" $(basename "$f" | cut -d_ -f1) "*) ;; *) echo "==> deleting $f (not wanted)"; rm -f "$f" ;; esac
done
if [ -n "$need" ]; then
  echo "==> apt-get download (amd64):$need"
  mkdir -p /tmp/rbpose-apt-amd64/partial
  o="-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/rbpose-apt-amd64"
  # shellcheck disable=SC2086
  if ! { apt-get $o update -qq && (cd "$OUT/gl" && apt-get $o download -qq $need); }; then
    echo "REGISTRY UNREACHABLE: apt-get download of$need failed (no Debian mirror?)" >&2
    exit 3
  fi
else
  echo "==> glvnd packages: all in $OUT/gl"
fi

# 3. The benchmarked object's mesh and texture.
mesh=assets/ycb/meshes/$OBJECT.msh
tex=assets/ycb/textures/$OBJECT.png
[ -f "$mesh" ] && [ -f "$tex" ] || { echo "missing $mesh / $tex: run .venv/bin/rbpose assets fetch" >&2; exit 1; }
mkdir -p "$OUT/assets/ycb/meshes" "$OUT/assets/ycb/textures"
cp -u "$mesh" "$OUT/assets/ycb/meshes/"
cp -u "$tex" "$OUT/assets/ycb/textures/"

# 4. One version of each package, or pip stops the whole install.
dups=$(ls "$OUT"/*.whl | xargs -n1 basename | sed -E 's/-[0-9].*//' | tr 'A-Z-' 'a-z_' | sort | uniq -d)
[ -z "$dups" ] || { echo "several versions of: $dups (delete the old wheels from $OUT)" >&2; exit 1; }

# 5. The size of everything that travels (bytes of the files, in MiB).
"$PY" - "$OUT" "$MAX_MIB" <<'EOF'
import os, subprocess, sys
from pathlib import Path
out, max_mib = Path(sys.argv[1]), float(sys.argv[2])

def size(paths):
    return sum(p.stat().st_size for p in paths if p.is_file() and not p.is_symlink())

def git(*args):
    return [Path(p) for p in subprocess.run(["git", *args, "-z"], capture_output=True, check=True).stdout
            .decode().split("\0") if p]

tracked = git("ls-files")
untracked = git("ls-files", "--others", "--exclude-standard")
wheels = [p for p in out.rglob("*")]
mib = lambda b: b / 2**20
t, u, w = size(tracked), size(untracked), size(wheels)
total = t + u + w
print(f"==> {out}: {mib(w):.1f} MiB ({len(list(out.glob('*.whl')))} wheels {mib(size(out.glob('*.whl'))):.1f} MiB, "
      f"gl {mib(size(out.glob('gl/*'))):.1f} MiB, assets {mib(size(out.rglob('assets/**/*'))):.1f} MiB)")
print(f"==> tracked tree {mib(t):.1f} MiB + untracked (not ignored) {mib(u):.1f} MiB + {out} {mib(w):.1f} MiB "
      f"= {mib(total):.1f} MiB travels (limit {max_mib:g} MiB)")
if mib(total) > max_mib:
    big = sorted(((p.stat().st_size, p) for p in tracked + untracked + wheels if p.is_file()), reverse=True)[:8]
    print(f"TOO BIG: {mib(total):.1f} MiB would travel, over the {max_mib:g} MiB limit. Largest files:", file=sys.stderr)
    for s, p in big:
        print(f"  {mib(s):6.1f} MiB  {p}", file=sys.stderr)
    sys.exit(1)
EOF
