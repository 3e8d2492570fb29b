#!/usr/bin/env bash
# The GPU check, in one command, for a machine with an NVIDIA GPU, its own Python 3.12 with a CUDA torch, and NO
# package registry (e.g. the device machine, which gets ONE try: every step is built to get through and report,
# whatever fails). Prepare the wheels here first, then carry `.wheelhouse` (everything that travels, the tracked
# tree included, must stay within 60 MiB; prepare_wheelhouse.sh checks it):
#
#   benchmarks/prepare_wheelhouse.sh             # here: .wheelhouse/ (7 wheels, glvnd debs, the object's mesh)
#   benchmarks/gpu_check.sh                      # there: one JSON object (also in $OUT/ or runs/), then SUMMARY
#   benchmarks/gpu_check.sh --cpu --repeats 1    # here: a dry run on the CPU, reduced sizes, fast profile
#
# Steps:
# 1. Headless EGL: when libEGL.so.1 or libOpenGL.so.0 cannot be loaded (without libOpenGL, PyOpenGL falls back to
#    libGL, which needs X11), glvnd's packages from .wheelhouse/gl are unpacked into the venv and put first on
#    LD_LIBRARY_PATH (no root needed, the system untouched). On CUDA, an NVIDIA EGL vendor file is registered
#    when the driver's libEGL_nvidia is there but no vendor file names it.
# 2. A venv with --system-site-packages that also sees the site-packages of the given Python (its CUDA torch is
#    reused, even when that Python is itself a venv), and rbpose's src/ through a .pth file: rbpose is not built
#    (no setuptools needed); `$VENV/bin/rbpose` runs `python -m rbpose.services.cli`.
# 3. rbpose's other dependencies from .wheelhouse (--no-index; those the machine already has are kept) and pyrender
#    with --no-deps; then every module is imported once (pyrender as rbpose imports it, its X11 viewer stubbed)
#    and the missing ones are reported.
# 4. `rbpose bench gpu` (a real GPU worker process scoring over Zenoh on loopback; the test frame is rendered
#    headless with EGL, or synthetic when rendering fails: the JSON's "frame" and "render_error" say which) and
#    `rbpose bench score --profiles full` (in-process crop -> encode -> compare), each under a time limit.
# 5. One JSON object (machine, versions, glvnd, both benchmarks or their error and log tail), printed and written
#    to $RESULTS/gpu_check.json, then, printed last, one line that a cut-off output still shows:
#      SUMMARY ok=True torch=2.11.0+cu… gpu=NVIDIA_H100… p100_ms=… batch_gain=… full_rois_s=… frame=rendered …
#    p100_ms: bench gpu's median latency at 100 particles (latency_vs_particles.100.median_ms); batch_gain: its
#    cross-track batching gain (batching.gain); <profile>_rois_s: bench score's best rois_per_s over the batch
#    sizes of that profile (full_rois_s always named); then frame (rendered / synthetic), device, worker (the
#    device the GPU worker reported), seconds, missing (packages not installed or not importable); "-" if none.
# The whole check stays within 8 minutes (BUDGET_S=470).
#
# Options: --cpu (device cpu, reduced sizes, bench score's fast profile: the full one takes minutes on a CPU),
# --quick (reduced sizes on the GPU too), --repeats N (timed runs per size with reduced sizes; default 3),
# --profiles P (bench score's profiles; default full), --no-render (bench gpu uses the synthetic frame),
# --unpack-gl (unpack the glvnd debs even when the machine has the libraries: tests step 1), --python PY (default
# $PYTHON or python3), --wheelhouse DIR (default .wheelhouse), --venv DIR (default /tmp/rbpose-gpu-check).
# Results: $OUT/gpu_check/ when $OUT is set, else runs/gpu_check/ (one .json and .log per benchmark).
# Exit status: 0 when both benchmarks produced JSON (ok=True), 1 otherwise, 2 when the check could not start.
set -uo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
T_START=$(date +%s)
BUDGET_S=${BUDGET_S:-470}  # 8 minutes, less a margin for the summary
DEVICE=cuda
QUICK=0
REPEATS=3
RENDER=1
FORCE_GL=0
PROFILES=full
PY=${PYTHON:-python3}
WH=.wheelhouse
VENV=/tmp/rbpose-gpu-check
OBJECT=006_mustard_bottle
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu) DEVICE=cpu; QUICK=1; PROFILES=fast ;;
    --quick) QUICK=1 ;;
    --profiles) PROFILES=$2; shift ;;
    --repeats) REPEATS=$2; shift ;;
    --no-render) RENDER=0 ;;
    --unpack-gl) FORCE_GL=1 ;;
    --python) PY=$2; shift ;;
    --wheelhouse) WH=$2; shift ;;
    --venv) VENV=$2; shift ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
summary_fail() {  # the SUMMARY line when the check cannot get as far as its own summary
  echo "SUMMARY ok=False torch=- gpu=- p100_ms=- batch_gain=- full_rois_s=- frame=- error=$1"
}
WH=$(cd "$WH" 2>/dev/null && pwd) || {
  echo "no wheelhouse $WH: run benchmarks/prepare_wheelhouse.sh first" >&2; summary_fail no_wheelhouse; exit 2; }
RESULTS=${OUT:-$REPO/runs}/gpu_check
mkdir -p "$RESULTS"
log() { echo "[gpu_check $(( $(date +%s) - T_START ))s] $*" >&2; }
left() { echo $(( BUDGET_S - ($(date +%s) - T_START) )); }
can_load() {  # library... : all of them can be dlopen'ed (with the current LD_LIBRARY_PATH)
  "$PY" -c "import ctypes, sys
for n in sys.argv[1:]: ctypes.CDLL(n)" "$@" 2>/dev/null
}
command -v "$PY" >/dev/null 2>&1 || { echo "no Python $PY" >&2; summary_fail no_python; exit 2; }
log "python $PY ($("$PY" --version 2>&1)), device $DEVICE, wheelhouse $WH, results in $RESULTS"
export PYOPENGL_PLATFORM=egl PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INDEX=1

# 2a. The venv (first: step 1 unpacks into it), seeing the given Python's packages (its CUDA torch) after its own.
log "venv $VENV from $PY"
rm -rf "$VENV"
# Without ensurepip in the base interpreter, the venv gets no pip of its own and uses the given Python's (bridged).
"$PY" -m venv --system-site-packages "$VENV" 2>"$RESULTS/venv.log" \
  || { rm -rf "$VENV"; "$PY" -m venv --system-site-packages --without-pip "$VENV" 2>>"$RESULTS/venv.log"; } \
  || { echo "cannot create a venv with $PY (see $RESULTS/venv.log)" >&2; summary_fail no_venv; exit 2; }
VPY=$VENV/bin/python

# 1. Headless EGL: glvnd's libEGL / libOpenGL when the machine lacks either (the NVIDIA driver brings the vendor
# part, libEGL_nvidia). Unpacked into the venv and put first on LD_LIBRARY_PATH: the system is left untouched.
GL_NOTE=system
if [ "$FORCE_GL" = 1 ] || ! can_load libEGL.so.1 || ! can_load libOpenGL.so.0; then
  if ls "$WH"/gl/*.deb >/dev/null 2>&1; then
    log "unpacking $(ls "$WH"/gl/*.deb | wc -l) glvnd packages from $WH/gl into $VENV/gl"
    # Python's tarfile reads the .deb (an ar archive holding data.tar.xz); dpkg -x when that fails (zstd).
    for f in "$WH"/gl/*.deb; do
      "$PY" - "$f" "$VENV/gl" <<'EOF' 2>>"$RESULTS/gl.log" || dpkg -x "$f" "$VENV/gl" 2>>"$RESULTS/gl.log" \
        || log "WARNING: cannot unpack $f (see $RESULTS/gl.log)"
import io, sys, tarfile
data, dest = open(sys.argv[1], "rb").read(), sys.argv[2]
assert data[:8] == b"!<arch>\n", "not a .deb"
pos = 8
while pos + 60 <= len(data):
    name, size = data[pos:pos + 16].decode().strip().rstrip("/"), int(data[pos + 48:pos + 58])
    if name.startswith("data.tar"):
        with tarfile.open(fileobj=io.BytesIO(data[pos + 60:pos + 60 + size])) as tar:
            tar.extractall(dest, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
        sys.exit(0)
    pos += 60 + size + size % 2
sys.exit("no data.tar member")
EOF
    done
    GL_LIBS=$(find "$VENV/gl" -name 'libEGL.so.1' -printf '%h\n' 2>/dev/null | head -1)
    if [ -n "$GL_LIBS" ]; then
      export LD_LIBRARY_PATH=$GL_LIBS${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
      GL_NOTE="unpacked into $GL_LIBS"
    else
      GL_NOTE="unpacking failed"
    fi
  else
    GL_NOTE="missing, and no $WH/gl/*.deb"
  fi
  can_load libEGL.so.1 libOpenGL.so.0 || GL_NOTE="$GL_NOTE; libEGL.so.1 / libOpenGL.so.0 still not loadable"
  log "glvnd: $GL_NOTE"
fi
if [ "$DEVICE" = cuda ]; then
  # The NVIDIA EGL vendor file: the container's own, or one written for the driver's libEGL_nvidia.
  vendor_dirs="/usr/share/glvnd/egl_vendor.d /etc/glvnd/egl_vendor.d"
  if ! ls $vendor_dirs 2>/dev/null | grep -i nvidia >/dev/null; then
    nv=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
    if [ ! -f "$nv" ] && can_load libEGL_nvidia.so.0; then
      nv=$VENV/10_nvidia.json
      echo '{"file_format_version": "1.0.0", "ICD": {"library_path": "libEGL_nvidia.so.0"}}' >"$nv"
    fi
    if [ -f "$nv" ]; then
      export __EGL_VENDOR_LIBRARY_FILENAMES=$nv
      log "EGL vendor file $nv"
    else
      log "WARNING: no NVIDIA EGL vendor (libEGL_nvidia.so.0 not loadable): rendering may fall back to Mesa or fail"
    fi
  fi
fi

# 2b. rbpose from this checkout's src/ through a .pth file; a .pth bridging the given Python's site-packages.
site_dir=$("$VPY" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
echo "$REPO/src" >"$site_dir/_rbpose_src.pth"
"$PY" - "$site_dir/_rbpose_host_python.pth" <<'EOF'
import site, sys
# `import` lines of a .pth file run at start-up; addsitedir also reads the .pth files of those folders.
dirs = [d for d in site.getsitepackages() if d]
with open(sys.argv[1], "w") as f:
    f.write("import site; " + "; ".join(f"site.addsitedir({d!r})" for d in dirs) + "\n")
EOF
printf '#!/bin/sh\nexec "%s" -m rbpose.services.cli "$@"\n' "$VPY" >"$VENV/bin/rbpose"
chmod +x "$VENV/bin/rbpose"

# 3. Dependencies from the wheelhouse (pyproject.toml's list minus torch; what is already there is kept).
mapfile -t REQS < <("$VPY" - <<'EOF'
import tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
print("\n".join(d for d in deps if not d.replace(" ", "").lower().startswith("torch")))
EOF
)
INSTALL_FAILED=()
if ! "$VPY" -m pip --version >/dev/null 2>&1; then
  # No pip anywhere: unpack the wheels whose distribution is not installed straight into the venv (they are plain
  # purelib / platlib wheels without scripts); pip's steps below then only record what is missing.
  log "WARNING: no pip: unpacking the wheels from $WH into $site_dir"
  "$VPY" - "$WH" "$site_dir" <<'EOF' >>"$RESULTS/pip.log" 2>&1 || log "WARNING: unpacking the wheels failed"
import importlib.metadata as md, sys, zipfile
from pathlib import Path
for whl in sorted(Path(sys.argv[1]).glob("*.whl")):
    try:
        md.version(whl.name.split("-")[0])
    except md.PackageNotFoundError:
        zipfile.ZipFile(whl).extractall(sys.argv[2])
        print("unpacked", whl.name)
EOF
fi
log "installing ${#REQS[@]} dependencies from $WH"
if ! timeout 150 "$VPY" -m pip install -q --no-index --find-links "$WH" "${REQS[@]}" >"$RESULTS/pip.log" 2>&1; then
  log "one install failed; installing one by one (see $RESULTS/pip.log)"
  for r in "${REQS[@]}"; do
    timeout 60 "$VPY" -m pip install -q --no-index --find-links "$WH" "$r" >>"$RESULTS/pip.log" 2>&1 \
      || INSTALL_FAILED+=("$r")
  done
fi
# pyrender without its pins (it pins PyOpenGL 3.1.0, which breaks rendering).
timeout 60 "$VPY" -m pip install -q --no-index --no-deps --find-links "$WH" pyrender==0.1.45 >>"$RESULTS/pip.log" 2>&1 \
  || INSTALL_FAILED+=("pyrender")
[ ${#INSTALL_FAILED[@]} -eq 0 ] || log "WARNING: not installed: ${INSTALL_FAILED[*]}"
# Every module once (pyrender's own import needs no X11: rbpose.scene.renderer stubs its viewer).
MISSING=$(timeout 120 "$VPY" - "$REPO/src" <<'EOF' 2>"$RESULTS/imports.log"
import importlib, sys
bad = []
for m in ("torch numpy scipy cv2 matplotlib PIL yaml psutil tqdm six imageio networkx zenoh msgpack OpenGL trimesh "
          "freetype pyglet rbpose rbpose.scene.renderer").split():
    try:
        mod = importlib.import_module(m)
    except Exception as e:  # noqa: BLE001
        print(f"{m}: {type(e).__name__}: {e}", file=sys.stderr)
        bad.append(m)
    else:
        if m == "rbpose" and not mod.__file__.startswith(sys.argv[1]):
            print(f"rbpose from {mod.__file__}, not {sys.argv[1]}", file=sys.stderr)
try:  # pyrender as rbpose imports it (its viewer stubbed; loads libEGL and libOpenGL, creates no context)
    from rbpose.scene.renderer import _import_pyrender
    _import_pyrender()
except Exception as e:  # noqa: BLE001
    print(f"pyrender: {type(e).__name__}: {e}", file=sys.stderr)
    bad.append("pyrender")
print(" ".join(bad))
EOF
) || MISSING="${MISSING:-} (import check failed)"
[ -z "$MISSING" ] || log "WARNING: cannot import: $MISSING (see $RESULTS/imports.log)"

# The benchmarked object's mesh: the repo's assets/, else the copy in the wheelhouse.
if [ ! -f "assets/ycb/meshes/$OBJECT.msh" ] && [ -f "$WH/assets/ycb/meshes/$OBJECT.msh" ]; then
  export RBPOSE_ASSETS=$WH/assets
fi

# 4. The benchmarks, each under a time limit.
if [ "$QUICK" = 1 ]; then
  GPU_ARGS=(--sizes 1,50,100 --repeats "$REPEATS" --tracks 4 --rounds 2)
  SCORE_ARGS=(--sizes 1,100,400 --repeats "$REPEATS" --threads 2)
else
  GPU_ARGS=()
  SCORE_ARGS=(--threads 4)
fi
[ "$RENDER" = 1 ] || GPU_ARGS+=(--no-render)
bench() {  # name, time limit (s), rbpose arguments...
  local name=$1 limit=$2
  shift 2
  local l
  l=$(left)
  [ "$limit" -lt "$l" ] || limit=$l
  if [ "$limit" -lt 20 ]; then
    echo "not run: out of time" >"$RESULTS/$name.log"
    : >"$RESULTS/$name.json"
    return 1
  fi
  log "rbpose $* (limit ${limit}s)"
  timeout -k 10 "$limit" "$VPY" -m rbpose.services.cli "$@" >"$RESULTS/$name.json" 2>"$RESULTS/$name.log"
  local rc=$?
  log "$name: exit $rc$([ $rc = 124 ] && echo ' (time limit)')"
  return $rc
}
MODELS=${RBPOSE_MODELS:-src/rbpose/models}
if [ -f "$MODELS/$OBJECT/model.json" ]; then
  bench bench_gpu 240 bench gpu --object "$OBJECT" --device "$DEVICE" --render-timeout 90 "${GPU_ARGS[@]}"
else
  echo "no model folder $MODELS/$OBJECT (model.json missing): bench gpu needs one" >"$RESULTS/bench_gpu.log"
  : >"$RESULTS/bench_gpu.json"
fi
bench bench_score 200 bench score --device "$DEVICE" --profiles "$PROFILES" "${SCORE_ARGS[@]}"

# 5. One JSON object: machine, versions, both benchmarks (or their error and log tail); then the SUMMARY line.
rm -f "$RESULTS/summary.txt"
timeout 60 "$VPY" - "$RESULTS" "$DEVICE" "$(( $(date +%s) - T_START ))" "${INSTALL_FAILED[*]:-}" "$MISSING" \
  "$GL_NOTE" <<'EOF'
import json, platform, subprocess, sys
from pathlib import Path
results, device, seconds = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
failed, missing, gl = sys.argv[4].split(), sys.argv[5].split(), sys.argv[6]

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
    "glvnd": gl, "not_installed": failed, "not_importable": missing, "seconds": seconds,
    "bench_gpu": bench("bench_gpu"), "bench_score": bench("bench_score"),
}
ok = all("error" not in out[k] for k in ("bench_gpu", "bench_score"))
out["ok"] = ok
(results / "gpu_check.json").write_text(json.dumps(out, indent=1))
print(json.dumps(out, indent=1))

def dig(d, *path):
    for k in path:
        try:
            d = d[k]
        except (KeyError, IndexError, TypeError):
            return None
    return d

g, s = out["bench_gpu"], out["bench_score"]
best = {"full": None}  # profile -> its best RoIs/s over the batch sizes (objects are named random_<profile>)
for p in dig(s, "profiles") or []:
    rates = [r.get("rois_per_s") for r in (dig(p, "batch_sizes") or []) if isinstance(r, dict)]
    rates = [r for r in rates if isinstance(r, (int, float))]
    if rates:
        best[str(dig(p, "object") or "?").removeprefix("random_")] = max(rates)
name = versions.get("cuda_device") or (out["gpu"] or "").split(",")[0] or None
fields = {
    "ok": ok, "torch": versions.get("torch"), "gpu": name, "p100_ms": dig(g, "latency_vs_particles", "100", "median_ms"),
    "batch_gain": dig(g, "batching", "gain"), **{f"{k}_rois_s": v for k, v in best.items()},
    "frame": dig(g, "frame"), "device": device, "worker": dig(g, "worker", "device"), "seconds": seconds,
    "missing": ",".join(failed + missing) or None,
}
fmt = lambda v: "-" if v is None or v == "" else "_".join(str(v).split())[:80]
line = "SUMMARY " + " ".join(f"{k}={fmt(v)}" for k, v in fields.items())
(results / "summary.txt").write_text(line + "\n")
print(line, flush=True)
sys.exit(0 if ok else 1)
EOF
rc=$?
if [ ! -s "$RESULTS/summary.txt" ]; then
  summary_fail "summary_step_exit_$rc"
  [ "$rc" -ne 0 ] || rc=1
fi
exit $rc
