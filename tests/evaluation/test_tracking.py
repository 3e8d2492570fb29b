"""Scoring a recording: what the compute budget chose, from the recorded poses."""

from __future__ import annotations

from rbpose.evaluation.tracking import particle_counts


def test_particle_counts_of_recorded_poses():
    poses = [{"n_particles": n, "budget_ms": 26.7} for n in (100, 75, 56, 42, 42, 42, 42, 42, 42, 42)]
    c = particle_counts(poses + [{"n_particles": 0, "budget_ms": 0.0}])  # a pose that said nothing is left out
    assert c["min"] == 42 and c["max"] == 100 and c["p50"] == 42.0 and c["budget_ms_p50"] == 26.7
    assert 42.0 <= c["p10"] <= 75.0
    assert particle_counts([{"status": "ok"}]) == {}  # a recording made before the budget existed
    off = particle_counts([{"n_particles": 100, "budget_ms": 0.0}])
    assert off["p50"] == 100.0 and off["budget_ms_p50"] is None  # budget off: counts said, no target
