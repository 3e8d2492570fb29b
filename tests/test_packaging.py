"""Packaging: everything is importable under the ``rbpose`` namespace and nothing generic is installed."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import subprocess
import sys

import pytest

from rbpose.services.cli import COMMANDS

SUBPACKAGES = ["proto", "common", "scene", "aae", "gpu_worker", "filter_worker", "services", "evaluation", "client"]


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackages_live_under_rbpose_only(name, tmp_path):
    assert importlib.util.find_spec(f"rbpose.{name}") is not None
    # Outside the repository, the bare names must not resolve to our folders.
    code = f"import importlib.util, sys; s = importlib.util.find_spec({name!r}); print(s.origin if s else None)"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    origin = out.stdout.strip()
    assert origin == "None" or "rbpose" not in origin and "/work/main/" not in origin, origin


def test_one_console_script():
    eps = [e for e in importlib.metadata.entry_points(group="console_scripts") if e.value.startswith("rbpose.")]
    assert [(e.name, e.value) for e in eps] == [("rbpose", "rbpose.services.cli:main")]


def test_every_command_has_help():
    for name in COMMANDS:
        out = subprocess.run([sys.executable, "-m", "rbpose.services.cli", name, "--help"], capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0 and "usage: rbpose" in out.stdout, (name, out.stderr[-500:])


@pytest.mark.slow
def test_plain_install_runs_the_demo_from_another_folder(tmp_path):
    """`pip install .` (not editable) into a fresh venv: the package, its shipped models and its command work
    from a folder that is not the checkout (the dependencies come from the test's own environment through a
    plain path line, so nothing is downloaded, and the checkout's editable finder is not loaded)."""
    import json
    import sysconfig
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(wheels), str(repo)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("rbpose-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (Path(site) / "_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                          capture_output=True, text=True, timeout=300)
    assert inst.returncode == 0, inst.stderr[-2000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RBPOSE_MODELS")}
    env.update(RBPOSE_ASSETS=str(repo / "assets"), PYTHONUNBUFFERED="1")
    where = subprocess.run([str(py), "-c", "import rbpose, rbpose.common.paths as p; "
                            "print(rbpose.__file__); print(sorted(p.shipped_model_folders()))"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr[-2000:]
    origin, models = where.stdout.splitlines()
    assert origin.startswith(site) and "006_mustard_bottle" in models, where.stdout
    demo = subprocess.run([str(venv / "bin" / "rbpose"), "demo", "--frames", "20", "--no-video",
                           "--occlusion-start", "-1"], cwd=elsewhere, env=env, capture_output=True, text=True,
                          timeout=300)
    assert demo.returncode == 0, demo.stderr[-3000:]
    (summary,) = (elsewhere / "runs").glob("*/summary.json")  # outputs under the current folder
    assert json.loads(summary.read_text())["poses"] > 0
