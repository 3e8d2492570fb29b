"""The filter bench runs end to end on a small configuration and reports what it promises."""

from __future__ import annotations

from rbpose.filter_worker.params import FilterParams
from rbpose.services.bench.filter import bench_step
from tests.filter_worker.filter_fixtures import K, grid_codebook, grid_graph


def test_bench_step_reports_timings_and_support_sizes():
    r = bench_step(grid_codebook(), grid_graph(), K, FilterParams(n_particles=30), frames=6, warmup=2, seed=0)
    assert r["status"] == "ok" and r["plan_support_max"] >= r["plan_support_mean"] > 0
    assert 0 < r["median_ms"] <= r["p90_ms"] and len(r["median_plan_update_estimate_ms"]) == 3


def test_bench_refiner_times_a_chain_that_follows_the_object(mustard_model):
    from rbpose.services.bench.filter import bench_refiner

    r = bench_refiner(mustard_model, frames=12)
    assert r["frames"] == 12 and 0 < r["median_ms"] <= r["p90_ms"]
    assert r["final_error_mm"] < 10.0 and r["final_error_deg"] < 5.0, r
