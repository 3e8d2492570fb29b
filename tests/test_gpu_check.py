"""The GPU check's two scripts: what travels to the GPU machine fits, and the check runs end to end (on the CPU here)
and ends with its SUMMARY line.

``benchmarks/prepare_wheelhouse.sh`` downloads wheels (pip) and glvnd debs (apt-get) the first time and reuses
them afterwards; the test that needs it is skipped when neither registry can be reached.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
WHEELHOUSE = REPO / ".wheelhouse"
LIMIT_MIB = 60
WHEELS = {"eclipse_zenoh", "msgpack", "pyopengl", "trimesh", "freetype_py", "pyglet", "pyrender"}
REGISTRY_UNREACHABLE = 3  # prepare_wheelhouse.sh's exit status when pip / apt-get cannot download


@pytest.fixture(scope="module")
def prepared() -> subprocess.CompletedProcess:
    """One run of prepare_wheelhouse.sh for this module (fast when .wheelhouse is already complete)."""
    return subprocess.run(["bash", "benchmarks/prepare_wheelhouse.sh"], cwd=REPO, capture_output=True, text=True,
                          timeout=600)


def _files(*git_args: str) -> list[Path]:
    out = subprocess.run(["git", *git_args, "-z"], cwd=REPO, capture_output=True, check=True).stdout.decode()
    return [REPO / p for p in out.split("\0") if p]


def _mib(paths) -> float:
    return sum(p.stat().st_size for p in paths if p.is_file() and not p.is_symlink()) / 2**20


def test_what_travels_fits_within_60_mib(prepared):
    if prepared.returncode == REGISTRY_UNREACHABLE:
        pytest.skip(f"package registry unreachable: {prepared.stderr.strip().splitlines()[-1]}")
    assert prepared.returncode == 0, prepared.stdout[-2000:] + prepared.stderr[-3000:]
    tracked = _mib(_files("ls-files"))
    untracked = _mib(_files("ls-files", "--others", "--exclude-standard"))
    wheelhouse = _mib(WHEELHOUSE.rglob("*"))
    total = tracked + untracked + wheelhouse
    print(f"\ntracked {tracked:.1f} MiB + untracked {untracked:.1f} MiB + .wheelhouse {wheelhouse:.1f} MiB "
          f"= {total:.1f} MiB (limit {LIMIT_MIB})")
    assert total <= LIMIT_MIB
    names = {w.name.split("-")[0].lower() for w in WHEELHOUSE.glob("*.whl")}
    assert names == WHEELS  # no setuptools, nothing the GPU machine already has
    debs = {d.name.split("_")[0] for d in (WHEELHOUSE / "gl").glob("*.deb")}
    assert {"libegl1", "libopengl0", "libglvnd0"} <= debs
    assert (WHEELHOUSE / "assets/ycb/meshes/006_mustard_bottle.msh").is_file()
    # the script's own report agrees
    assert "travels (limit 60 MiB)" in prepared.stdout


def test_gpu_check_without_a_wheelhouse_still_ends_with_a_summary(tmp_path):
    p = subprocess.run(["bash", "benchmarks/gpu_check.sh", "--cpu", "--wheelhouse", str(tmp_path / "none")], cwd=REPO,
                       env=dict(os.environ, OUT=str(tmp_path)), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    last = p.stdout.strip().splitlines()[-1]
    assert last.startswith("SUMMARY ok=False ") and "error=no_wheelhouse" in last


def _summary(line: str) -> dict[str, str]:
    assert line.startswith("SUMMARY "), line
    return dict(kv.split("=", 1) for kv in line.split()[1:])


def _egl_renders_here() -> bool:
    return ctypes.util.find_library("EGL") is not None and any(Path("/usr/share/glvnd/egl_vendor.d").glob("*.json"))


@pytest.mark.slow
def test_cpu_dry_run_ends_with_an_ok_summary(prepared, tmp_path):
    """The whole check on the CPU, as on a headless machine: libX11 and libOpenGL cannot be loaded (invalid files
    first on LD_LIBRARY_PATH), so the check must unpack glvnd from the wheelhouse by itself and still render; then
    the venv bridging .venv's Python, both benchmarks, the JSON and the SUMMARY line last."""
    env = dict(os.environ, OUT=str(tmp_path / "out"))
    headless = prepared.returncode == 0
    if headless:
        wheelhouse = WHEELHOUSE
        fake = tmp_path / "headless"
        fake.mkdir()
        for name in ("libX11.so.6", "libOpenGL.so", "libOpenGL.so.0"):
            (fake / name).write_bytes(b"not a shared library\n")
        env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (str(fake), os.environ.get("LD_LIBRARY_PATH")) if p)
    else:  # everything is installed here already: an empty wheelhouse is enough for the rest of the check
        wheelhouse = tmp_path / "empty-wheelhouse"
        wheelhouse.mkdir()
    python = REPO / ".venv/bin/python"
    t0 = time.perf_counter()
    p = subprocess.run(
        ["bash", "benchmarks/gpu_check.sh", "--cpu", "--repeats", "1", "--python",
         str(python if python.is_file() else sys.executable), "--wheelhouse", str(wheelhouse),
         "--venv", str(tmp_path / "venv")],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=400,
    )
    seconds = time.perf_counter() - t0
    print(f"\nCPU dry run{' (headless: no libX11, no libOpenGL)' if headless else ''}: {seconds:.0f} s, "
          f"exit {p.returncode}\n{p.stderr[-3000:]}")
    lines = p.stdout.strip().splitlines()
    assert lines, p.stderr[-3000:]
    print(lines[-1])
    s = _summary(lines[-1])
    assert s["ok"] == "True", p.stdout[-4000:]
    assert p.returncode == 0
    assert s["torch"] != "-" and s["device"] == "cpu" and s["worker"] == "cpu"
    for k in ("p100_ms", "batch_gain", "fast_rois_s"):
        assert float(s[k]) > 0, k
    assert s["full_rois_s"] == "-"  # --cpu measures the fast profile only
    report = json.loads((tmp_path / "out/gpu_check/gpu_check.json").read_text())
    assert report["ok"] is True and report["not_importable"] == [] and report["not_installed"] == []
    assert report["bench_gpu"]["frame"] == s["frame"]
    if headless:
        assert report["glvnd"].startswith("unpacked into"), report["glvnd"]
        if _egl_renders_here():
            assert s["frame"] == "rendered", report["bench_gpu"].get("render_error")
    else:
        assert s["frame"] in ("rendered", "synthetic")
