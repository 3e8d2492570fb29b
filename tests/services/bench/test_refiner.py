"""``rbpose bench refiner``: the refiner alone over a (small, freshly generated) hard-scene kind."""

from __future__ import annotations

import argparse
import json


def test_the_refiner_alone_follows_a_plain_scene(tmp_path, capsys):
    from rbpose.services.bench import refiner

    p = argparse.ArgumentParser()
    refiner.add_arguments(p)
    args = p.parse_args(["--kinds", "plain", "--seeds", "1", "--frames", "12", "--cache", str(tmp_path), "--quiet"])
    assert refiner.run(args) == 0
    out = json.loads(capsys.readouterr().out)
    plain = out["kinds"]["plain"]
    assert plain["frames"] == 12 and plain["object"] == "006_mustard_bottle"
    # started at the truth, slow motion in plain view: the chain stays on the object
    assert plain["add_or_adds_01d"] > 80 and plain["add_auc"] > 70, plain
    assert plain["median_cpu_ms"] > 0 and out["machine"]["cores"] >= 1


def test_the_still_camera_mode_reports_per_object_errors_by_step(capsys):
    from conftest import REPO

    from rbpose.services.bench import refiner

    lmo = REPO / "assets" / "lmo"
    if not (lmo / "models").is_dir():  # install.sh fetches it (rbpose assets fetch lmo)
        import pytest

        pytest.skip("the LM-O dataset is not fetched")
    p = argparse.ArgumentParser()
    refiner.add_arguments(p)
    args = p.parse_args(["--dataset", str(lmo), "--objects", "5", "--max-images", "2", "--steps", "3", "--quiet"])
    assert refiner.run(args) == 0
    can = json.loads(capsys.readouterr().out)["objects"]["lmo_can"]
    assert can["instances"] == 2 and len(can["median_error_over_diameter_by_step"]) == 3
    assert 0.0 <= can["final_below_0.1d_fraction"] <= 1.0
