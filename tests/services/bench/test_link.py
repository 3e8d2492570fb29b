"""``rbpose bench link --quick`` end to end: two routers meshed through the link relay, the real services on
each side, one JSON object whose counters agree with the sizes of the messages it weighed."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_quick_link_bench_reports_rates_latency_and_bytes_each_way(mustard_model, tmp_path):
    env = dict(os.environ, RBPOSE_MODELS=str(mustard_model.parent))
    out = subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "bench", "link", "--quick", "--logs", str(tmp_path / "logs")],
        env=env, capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout)
    assert r["bench"] == "link" and r["shared_memory"] is False
    assert [(row["delay_ms"], row["rate_mbit"], row["encoding"]) for row in r["rows"]] == [
        (0.0, 100.0, "jpeg90"), (20.0, 100.0, "jpeg90")]
    frame = r["message_bytes"]["frame"]["jpeg90"]
    assert 10_000 < frame["mean"] < 500_000  # a 640x480 JPEG, far below the 921,600 raw bytes
    for row in r["rows"]:
        assert row["poses"] > 0 and row["frames_published_per_s"] > 5
        assert row["a_to_b_bytes_per_s"] > 0 and row["b_to_a_bytes_per_s"] > 0
        # A -> B carries the frames (and the small score requests): its bytes per frame are about a frame's size
        assert 0.8 * frame["mean"] < row["a_to_b_bytes_per_frame"] < 1.6 * frame["mean"], row
        assert row["latency_ms"]["p50"] is None or row["latency_ms"]["p50"] <= row["latency_ms"]["p99"]
    # score replies came back across the link (in time for an ``ok`` pose or not: that depends on the machine)
    assert any((row["score_replies_per_s"] or 0) > 0 and row["b_to_a_bytes_per_reply"] for row in r["rows"]), r["rows"]
    scores = {s["support"]: s for s in r["message_bytes"]["score"]}
    n = r["settings"]["particles"]
    assert scores[300]["reply_ok"] and scores[300]["reply_bytes"] > n * 300 * 2  # N x S float16 and more
    grown = scores[1000]["reply_bytes"] - scores[300]["reply_bytes"]
    assert abs(grown - n * 700 * 2) <= 16, grown  # 2 bytes a similarity (and a longer msgpack header)
    assert scores[300]["request_bytes"] > n * 3 * 4 + 300 * 4  # N x 3 float32 translations, S int32 indices
    # The filter's sparse form of the same request: at most half the dense reply (or the dense form itself, when
    # half the similarities or more are within the likelihood's reach), and growing far less with S.
    for size in (300, 1000, 2100):
        sparse = scores[size]["sparse"]
        assert sparse["reply_ok"] and 0 < sparse["kept_fraction"] <= 1, sparse
        assert sparse["reply_bytes"] <= scores[size]["reply_bytes"] + 64, (size, sparse)
        kept = sparse["kept_fraction"] * n * size  # 4 bytes each (uint16 column, float16 value)
        if sparse["kept_fraction"] < 0.5:
            dense_sims = 2 * n * size
            # (+ 256: the four sparse fields' names and array headers)
            assert sparse["reply_bytes"] <= scores[size]["reply_bytes"] - dense_sims + 4 * kept + 2 * n + 256, sparse
    for kind in ("frame_info", "pose_estimate", "worker_status"):
        assert 50 < r["message_bytes"][kind]["mean"] < 10_000, kind
    total = r["relay_total"]
    assert total["final"] and total["forward"]["bytes_out"] > 0 and total["backward"]["bytes_out"] > 0
