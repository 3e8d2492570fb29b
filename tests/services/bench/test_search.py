"""`rbpose bench search`: the global search's finds on the hard scenes, scored by the real scorer and models."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rbpose.services.bench.search import find_errors

# Right finds of 10 searches on the first 31 frames of plain scene 0 (the mustard bottle in plain view): 5 with the
# refinement over the 8 best distinct cells (the default), 0 with the find's cell alone (search_refine_cells=1),
# measured on a 2-core AMD EPYC without AMX (session 21); the bar fails the old refinement.
BAR_RIGHT = 3
K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def test_a_find_is_measured_in_the_image_against_the_projected_diameter_and_in_depth_relatively():
    true = np.array([0.0, 0.0, 1.0])
    # 0.2 m diameter at 1 m: 120 px across; 3 cm sideways is 18 px, 0.15 of it
    e = find_errors(np.array([0.03, 0.0, 1.0]), true, K, 0.2)
    assert e == {"image_error": 0.15, "depth_error": 0.0}
    e = find_errors(np.array([0.0, 0.0, 1.2]), true, K, 0.2)  # along the ray: no image error
    assert e == {"image_error": 0.0, "depth_error": 0.2}


@pytest.mark.slow
def test_searches_on_a_plain_scene_find_the_object_and_report_every_search(tmp_path: Path) -> None:
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", OMP_WAIT_POLICY="PASSIVE")
    out = tmp_path / "search.json"
    r = subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "bench", "search", "--kinds", "plain", "--seeds", "1",
         "--frames", "31", "--every", "3", "--cache", str(tmp_path / "cache"), "--json-out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads(r.stdout)
    assert report == json.loads(out.read_text())
    rows, pooled = report["searches"], report["pooled"]
    assert [s["frame"] for s in rows] == list(range(0, 30, 3))  # the mustard bottle is in plain view throughout
    assert pooled["searches"] == 10 == pooled["right"] + pooled["wrong"] + pooled["missed"]
    for s in rows:
        assert s["found"] == (s["image_error"] is not None) and s["rois"] >= 400
        assert s["right"] == (s["found"] and s["image_error"] <= 0.25 and s["depth_error"] <= 0.15)
    assert pooled["right"] >= BAR_RIGHT, pooled


def test_a_bad_filter_parameter_is_refused_before_any_scene_is_generated(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    r = subprocess.run([sys.executable, "-m", "rbpose.services.cli", "bench", "search", "--kinds", "plain",
                        "--seeds", "1", "--frames", "2", "--cache", str(cache), "--param", "search_refine_cells=0",
                        "--quiet"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "search_refine_cells" in r.stderr and "--param" in r.stderr, r.stderr[-1500:]
    assert not cache.exists() or not any(cache.iterdir())
