#!/usr/bin/env bash
# The GPU check, in one command, for a machine with an NVIDIA GPU, its own Python 3.12 with a CUDA torch, and NO
# package registry (e.g. the device machine). Prepare the wheels here first, then carry `.wheelhouse`:
#
#   benchmarks/prepare_wheelhouse.sh             # here: .wheelhouse/ (wheels, libEGL debs, the object's mesh)
#   benchmarks/gpu_check.sh                      # there: prints one JSON object (also written to $OUT/ or runs/)
#   benchmarks/gpu_check.sh --cpu                # here: a dry run on the CPU with reduced sizes
#
# Steps: libEGL from .wheelhouse/gl when the machine has none; a venv with --system-site-packages that also sees
# the site-packages of the given Python (so its CUDA torch is reused, even when that Python is itself a venv);
# rbpose's other dependencies from .wheelhouse (--no-index; those the machine already has are kept); rbpose
# (editable) and pyrender with --no-deps; then `rbpose bench gpu --device cuda` (a real GPU worker process scoring
# over Zenoh on loopback; renders one frame of the object) and `rbpose bench score --device cuda --profiles full`
# (in-process crop -> encode -> compare). Every step has a time limit; the whole check stays within 8 minutes.
#
# Options: --cpu (device cpu, reduced sizes), --quick (reduced sizes on the GPU too), --python PY (default
# $PYTHON or python3), --wheelhouse DIR (default .wheelhouse), --venv DIR (default /tmp/rbpose-gpu-check).
# Exit status 0 when both benchmarks produced JSON.
set -uo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
T_START=$(date +%s)
BUDGET_S=${BUDGET_S:-470}  # 8 minutes, less a margin for the summary
DEVICE=cuda
QUICK=0
PY=${PYTHON:-python3}
WH=.wheelhouse
VENV=/tmp/rbpose-gpu-check
OBJECT=006_mustard_bottle
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu) DEVICE=cpu; QUICK=1 ;;
    --quick) QUICK=1 ;;
    --python) PY=$2; shift ;;
    --wheelhouse) WH=$2; shift ;;
    --venv) VENV=$2; shift ;;
    -h|--help) sed -n 2,21p "$0"; exit 0 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
WH=$(cd "$WH" 2>/dev/null && pwd) || { echo "no wheelhouse $WH: run benchmarks/prepare_wheelhouse.sh first" >&2; exit 2; }
RESULTS=${OUT:-$REPO/runs}/gpu_check
mkdir -p "$RESULTS"
log() { echo "[gpu_check $(( $(date +%s) - T_START ))s] $*" >&2; }
left() { echo $(( BUDGET_S - ($(date +%s) - T_START) )); }

# 1. Headless EGL: glvnd's libEGL / libOpenGL when the machine has none (the NVIDIA driver brings the vendor part).
# (grep without -q: an early exit would SIGPIPE ldconfig and, with pipefail, read as "not found")
if ! ldconfig -p 2>/dev/null | grep 'libEGL.so.1' >/dev/null; then
  if [ "$(id -u)" = 0 ] && ls "$WH"/gl/*.deb >/dev/null 2>&1; then
    log "no libEGL: unpacking $(ls "$WH"/gl/*.deb | wc -l) packages from $WH/gl"
    for f in "$WH"/gl/*.deb; do dpkg -x "$f" /; done
    ldconfig
  else
    log "WARNING: no libEGL.so.1 and no $WH/gl/*.deb to unpack (rendering will fail)"
  fi
fi
NV_EGL=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
if [ "$DEVICE" = cuda ] && [ -f "$NV_EGL" ] && ! ls /usr/share/glvnd/egl_vendor.d/*nvidia* >/dev/null 2>&1; then
  export __EGL_VENDOR_LIBRARY_FILENAMES=$NV_EGL
fi
export PYOPENGL_PLATFORM=egl PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INDEX=1

# 2. The venv, seeing the given Python's packages (its CUDA torch) after its own.
log "venv $VENV from $PY ($("$PY" --version 2>&1))"
rm -rf "$VENV"
# Without ensurepip in the base interpreter, the venv gets no pip of its own and uses the given Python's (bridged).
"$PY" -m venv --system-site-packages "$VENV" 2>"$RESULTS/venv.log" \
  || { rm -rf "$VENV"; "$PY" -m venv --system-site-packages --without-pip "$VENV"; } \
  || { echo "cannot create a venv with $PY" >&2; exit 2; }
VPY=$VENV/bin/python
site_dir=$("$VPY" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
"$PY" - "$site_dir/_rbpose_host_python.pth" <<'EOF'
import site, sys
# `import` lines of a .pth file run at start-up; addsitedir also reads the .pth files of those folders.
dirs = [d for d in site.getsitepackages() if d]
with open(sys.argv[1], "w") as f:
    f.write("import site; " + "; ".join(f"site.addsitedir({d!r})" for d in dirs) + "\n")
EOF

# 3. Dependencies from the wheelhouse (pyproject.toml's list minus torch; what is already there is kept).
mapfile -t REQS < <("$VPY" - <<'EOF'
import tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
print("\n".join(d for d in deps if not d.replace(" ", "").lower().startswith("torch")))
EOF
)
INSTALL_FAILED=()
log "installing ${#REQS[@]} dependencies from $WH"
if ! "$VPY" -m pip install -q --no-index --find-links "$WH" "${REQS[@]}" >"$RESULTS/pip.log" 2>&1; then
  log "one install failed; installing one by one (see $RESULTS/pip.log)"
  for r in "${REQS[@]}"; do
    "$VPY" -m pip install -q --no-index --find-links "$WH" "$r" >>"$RESULTS/pip.log" 2>&1 || INSTALL_FAILED+=("$r")
  done
fi
# 4. rbpose itself (editable: models/ and assets/ are found beside the code) and pyrender without their pins.
# pyproject's SPDX `license` string needs setuptools >= 77 to build (a Python 3.11 venv bundles 65).
"$VPY" -m pip install -q --no-index --find-links "$WH" "setuptools>=77" >>"$RESULTS/pip.log" 2>&1 \
  || INSTALL_FAILED+=("setuptools>=77")
"$VPY" -m pip install -q --no-index --no-deps --no-build-isolation -e . >>"$RESULTS/pip.log" 2>&1 \
  || INSTALL_FAILED+=("rbpose")
"$VPY" -m pip install -q --no-index --no-deps --find-links "$WH" pyrender==0.1.45 >>"$RESULTS/pip.log" 2>&1 \
  || INSTALL_FAILED+=("pyrender")
[ ${#INSTALL_FAILED[@]} -eq 0 ] || log "WARNING: not installed: ${INSTALL_FAILED[*]}"

# The benchmarked object's mesh: the repo's assets/, else the copy in the wheelhouse.
if [ ! -f "assets/ycb/meshes/$OBJECT.msh" ] && [ -f "$WH/assets/ycb/meshes/$OBJECT.msh" ]; then
  export RBPOSE_ASSETS=$WH/assets
fi

# 5. The benchmarks, each under a time limit.
if [ "$QUICK" = 1 ]; then
  GPU_ARGS=(--sizes 1,50,100 --repeats 3 --tracks 4 --rounds 2)
  SCORE_ARGS=(--quick --threads 2)
else
  GPU_ARGS=()
  SCORE_ARGS=(--threads 4)
fi
bench() {  # name, time limit (s), rbpose arguments...
  local name=$1 limit=$2
  shift 2
  local l
  l=$(left)
  [ "$limit" -lt "$l" ] || limit=$l
  if [ "$limit" -lt 20 ]; then
    echo "not run: out of time" >"$RESULTS/$name.log"
    return 1
  fi
  log "rbpose $* (limit ${limit}s)"
  timeout -k 10 "$limit" "$VENV/bin/rbpose" "$@" >"$RESULTS/$name.json" 2>"$RESULTS/$name.log"
  local rc=$?
  log "$name: exit $rc"
  return $rc
}
MODELS=${RBPOSE_MODELS:-src/rbpose/models}
if [ -f "$MODELS/$OBJECT/model.json" ]; then
  bench bench_gpu 240 bench gpu --object "$OBJECT" --device "$DEVICE" "${GPU_ARGS[@]}"
else
  echo "no model folder $MODELS/$OBJECT (model.json missing): bench gpu needs one" >"$RESULTS/bench_gpu.log"
  : >"$RESULTS/bench_gpu.json"
fi
bench bench_score 200 bench score --device "$DEVICE" --profiles full "${SCORE_ARGS[@]}"

# 6. One JSON object: machine, versions, both benchmarks (or their error and log tail).
"$VPY" - "$RESULTS" "$DEVICE" "$(( $(date +%s) - T_START ))" "${INSTALL_FAILED[*]:-}" <<'EOF'
import json, os, platform, subprocess, sys
from pathlib import Path
results, device, seconds, failed = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4].split()

def bench(name):
    text = (results / f"{name}.json").read_text() if (results / f"{name}.json").is_file() else ""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        log = (results / f"{name}.log").read_text(errors="replace") if (results / f"{name}.log").is_file() else ""
        return {"error": "no JSON output", "log_tail": log[-3000:]}

def run(cmd):
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return None

try:
    import torch
    versions = {"torch": torch.__version__, "cuda_available": torch.cuda.is_available(),
                "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
except Exception as exc:  # report it rather than fail the check
    versions = {"torch": f"not importable: {exc}"}
out = {
    "check": "gpu", "device": device, "python": platform.python_version(), **versions,
    "gpu": run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"]),
    "not_installed": failed, "seconds": seconds,
    "bench_gpu": bench("bench_gpu"), "bench_score": bench("bench_score"),
}
ok = all("error" not in out[k] for k in ("bench_gpu", "bench_score"))
out["ok"] = ok
(results / "gpu_check.json").write_text(json.dumps(out, indent=1))
print(json.dumps(out, indent=1))
sys.exit(0 if ok else 1)
EOF
