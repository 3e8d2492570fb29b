"""The hard-scene definitions of `rbpose bench accuracy` and their cache."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from rbpose.scene.assets import ensure_assets
from rbpose.scene.bop import BopDataset
from rbpose.scene.hard_scenes import FAMILIES, KINDS, YCBV_K, dataset_dir, ensure_dataset, family_key, kinds_by_name
from rbpose.scene.objects import get_object

SHIPPED = {"003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle", "010_potted_meat_can", "035_power_drill"}


def test_kinds_are_self_describing_and_use_the_shipped_objects() -> None:
    assert len(KINDS) >= 7 and len({k.name for k in KINDS}) == len(KINDS)
    for k in KINDS:
        fam = FAMILIES[k.family]
        assert k.object in fam.objects and k.object in SHIPPED and k.description and fam.description
        cfg = fam.config(240)
        assert (cfg.width, cfg.height, cfg.fps, cfg.background) == (640, 480, 30.0, "real")
        assert np.allclose(np.array(fam.K), YCBV_K)
    # the occluded target and its occluder come from the same scenes
    assert kinds_by_name(["occluded"])[0].family == kinds_by_name(["occluder"])[0].family
    assert [k.name for k in kinds_by_name(["orbit", "plain"])] == ["plain", "orbit"]  # table order
    with pytest.raises(ValueError, match="unknown kind"):
        kinds_by_name(["nope"])


def test_seeds_are_disjoint_from_each_other_and_from_the_demo() -> None:
    ranges = [range(f.seed_base, f.seed_base + 100) for f in FAMILIES.values()]
    seeds = [s for r in ranges for s in r]
    assert len(set(seeds)) == len(seeds)
    assert min(seeds) > 1000  # the demo and every scene tuned before used seeds 0-9 (and k * 1000 + scene)
    assert all(s % 1000 >= 100 for s in seeds)


def test_cache_key_follows_the_definition() -> None:
    ensure_assets()
    fam = FAMILIES["plain"]
    assert family_key(fam, 240) == family_key(fam, 240)
    assert family_key(fam, 240) != family_key(fam, 120)
    assert family_key(fam, 240) != family_key(dataclasses.replace(fam, seed_base=fam.seed_base + 1), 240)
    slower = dataclasses.replace(fam, config=lambda n: dataclasses.replace(fam.config(n), translation_speed=0.01))
    assert family_key(fam, 240) != family_key(slower, 240)
    assert dataset_dir(fam, 240).name.startswith("plain-240f-")


def test_datasets_are_generated_once_and_extended_by_seed(tmp_path) -> None:
    ensure_assets()
    fam = FAMILIES["hidden_jump"]
    root = ensure_dataset(fam, 3, 1, cache=tmp_path, progress=False)
    ds = BopDataset(root)
    assert ds.scene_ids == [0] and ds.names[get_object("010_potted_meat_can").bop_id] == "010_potted_meat_can"
    info = json.loads((root / "test" / "000000" / "scene_info.json").read_text())
    assert info["seed"] == fam.seed_base and info["objects"] == list(fam.objects)
    K = ds.scene(0).camera(2)[0]
    assert np.allclose(K, YCBV_K)
    rgb = root / "test" / "000000" / "rgb" / "000000.png"
    stamp = rgb.stat().st_mtime_ns
    assert ensure_dataset(fam, 3, 1, cache=tmp_path, progress=False) == root
    assert ensure_dataset(fam, 3, 2, cache=tmp_path, progress=False) == root
    assert BopDataset(root).scene_ids == [0, 1] and rgb.stat().st_mtime_ns == stamp  # scene 0 not rewritten
    assert json.loads((root / "test" / "000001" / "scene_info.json").read_text())["seed"] == fam.seed_base + 1
    assert not any(p.name.startswith(".staging") for p in root.iterdir())
