"""FilterParams: reference defaults, per-object overrides, validation."""

from __future__ import annotations

import pytest

from rbpose.filter_worker.params import FilterParams, ParamsError


def test_reference_defaults():
    p = FilterParams()
    # likelihood_sigma is calibrated to our encoder (0.02), not the reference 0.05: see params.py.
    assert (p.n_particles, p.n_init, p.likelihood_sigma) == (100, 300, 0.02)
    assert (p.sigma_uv_px, p.sigma_z_m, p.velocity_damping) == (5.0, 0.015, 0.5)
    # confidence_threshold is calibrated to our encoder (0.85), not the reference 0.6: see params.py.
    assert (p.ess_threshold, p.estimate_top_k, p.confidence_threshold) == (0.5, 300, 0.85)
    assert p.motion_model == "constant_velocity" and p.rotation_diffusion_deg == 10.0
    assert p.frame_interval_s == pytest.approx(1 / 30)


def test_from_dict_and_override_coerce_and_keep_the_rest():
    base = FilterParams().override(n_particles=50)
    p = FilterParams.from_dict({"sigma_uv_px": 3, "n_init": 200.0, "search_depths_m": [0.6, 1.2]}, base)
    assert p.n_particles == 50 and p.sigma_uv_px == 3.0 and isinstance(p.sigma_uv_px, float)
    assert p.n_init == 200 and isinstance(p.n_init, int) and p.search_depths_m == (0.6, 1.2)
    assert FilterParams.from_dict(p.to_dict()) == p
    assert FilterParams.from_dict(None) == FilterParams()


@pytest.mark.parametrize(
    ("change", "word"),
    [
        ({"n_particles": 0}, "n_particles"),
        ({"n_particles": 2.5}, "n_particles"),
        ({"likelihood_sigma": -0.1}, "likelihood_sigma"),
        ({"likelihood_sigma": float("nan")}, "likelihood_sigma"),
        ({"motion_model": "teleport"}, "motion_model"),
        ({"ess_threshold": 1.5}, "ess_threshold"),
        ({"min_depth_m": 3.0, "max_depth_m": 2.0}, "min_depth_m"),
        ({"global_top_k": 100}, "global_top_k"),
        ({"search_depths_m": ()}, "search_depths_m"),
        ({"search_threshold": 2.0}, "search_threshold"),
        ({"ok_max_ambiguity": 1.5}, "ok_max_ambiguity"),
        ({"ok_max_ambiguity": float("nan")}, "ok_max_ambiguity"),
        ({"doubt_lost_frames": 0}, "doubt_lost_frames"),
        ({"doubt_lost_frames": 2.5}, "doubt_lost_frames"),
        ({"find_ok_frames": 0}, "find_ok_frames"),
        ({"speed_noise": -0.5}, "speed_noise"),
        ({"search_refine_cells": 0}, "search_refine_cells"),
        ({"velocity": 1.0}, "unknown"),
    ],
)
def test_bad_values_raise_naming_the_field(change, word):
    with pytest.raises(ParamsError, match=word):
        FilterParams().override(**change)


def test_from_dict_rejects_non_dicts():
    with pytest.raises(ParamsError, match="dict"):
        FilterParams.from_dict([("n_particles", 3)])
