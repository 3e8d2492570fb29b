"""The encoder's measured CPU precision: the probe, the rule, the per-machine cache and $RBPOSE_DTYPE."""

from __future__ import annotations

import json

import pytest
import torch

from rbpose.aae.model import PROFILES, EncoderNet, load_encoder
from rbpose.aae.precision import (
    AGREEMENT_MIN,
    CANDIDATES,
    PROBE_BATCHES,
    PROBE_ROUNDS,
    SPEEDUP_MIN,
    choose_precision,
    cpu_encoder,
    measured_rates,
    probe_cpu_precision,
)

QUICK = 0.02  # s of timing per candidate: these tests check the cache and the rule, not the measurement


def _net() -> EncoderNet:
    torch.manual_seed(0)
    return EncoderNet(PROFILES["fast"]).requires_grad_(False)


def test_the_rule_takes_the_fastest_candidate_that_agrees_and_pays():
    agree = {"float32": 1.0, "bfloat16": 0.9999, "int8": 0.9998}
    assert choose_precision({"float32": 1000.0, "bfloat16": 2000.0, "int8": 3000.0}, agree)[0] == "int8"
    assert choose_precision({"float32": 1000.0, "bfloat16": 2000.0, "int8": 1900.0}, agree)[0] == "bfloat16"
    assert choose_precision({"float32": 1000.0, "bfloat16": 1500.0, "int8": 1600.0}, agree)[0] == "int8"
    assert choose_precision({"float32": 1000.0, "bfloat16": 1000.0 * SPEEDUP_MIN * 0.99}, agree)[0] == "float32"
    chosen, why = choose_precision({"float32": 1000.0, "bfloat16": 1500.0, "int8": 5000.0},
                                   {**agree, "int8": AGREEMENT_MIN - 0.01})
    assert chosen == "bfloat16" and "int8 refused" in why and "5,000" in why


def test_a_candidate_far_behind_fp32_gets_one_scout_call_and_the_others_every_round():
    # A scripted clock instead of the machine's: fp32 1,000 RoIs/s, "slow" 100 (bf16 on AVX2), "fast" 1,800 whose
    # scout call is cold (600, above half of fp32: it stays in); "dips" scouts at 900 and then times 400 in its
    # first round, so it is not timed again.
    speed = {"float32": [1000.0], "slow": [100.0], "fast": [600.0, 1800.0], "dips": [900.0, 400.0, 5000.0]}
    calls: list[tuple[str, tuple[int, ...], int]] = []

    def timer(name, batches, seconds, warmup=3, min_calls=5):
        calls.append((name, tuple(batches), min_calls))
        rate = speed[name][min(len([c for c in calls if c[0] == name]) - 1, len(speed[name]) - 1)]
        return {**{f"batch{b}_ms": 1000.0 * b / rate for b in batches},
                **{f"batch{b}_rois_per_s": rate for b in batches}}

    rates = measured_rates({n: n for n in speed}, seconds=0.1, timer=timer)
    assert rates == {"float32": 1000.0, "slow": 100.0, "fast": 1800.0, "dips": 400.0}
    scout = (PROBE_BATCHES[0],)
    assert [c for c in calls if c[0] == "slow"] == [("slow", scout, 1)]
    assert [c[1] for c in calls if c[0] == "fast"] == [scout] + [PROBE_BATCHES] * PROBE_ROUNDS
    assert [c[1] for c in calls if c[0] == "dips"] == [scout, PROBE_BATCHES]
    assert all(c[1] == PROBE_BATCHES and c[2] == 5 for c in calls if c[0] == "float32")


def test_the_probe_measures_every_candidate_and_leaves_the_weights_exact():
    net = _net()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    probe, encoders = probe_cpu_precision(net, seconds=QUICK)
    assert set(probe.rois_per_s) | set(probe.skipped) == set(CANDIDATES) and min(probe.rois_per_s.values()) > 0
    assert "int8" in probe.rois_per_s, probe.skipped  # onnxruntime is a dependency: it must be measured
    assert probe.agreement["float32"] == pytest.approx(1.0, abs=1e-5)
    for name in ("bfloat16", "int8"):  # both usable precisions for this network
        assert probe.agreement[name] >= AGREEMENT_MIN, (name, probe.agreement)
    assert probe.chosen in probe.rois_per_s and encoders[probe.chosen].precision == probe.chosen
    for k, v in net.state_dict().items():  # the probe worked on copies: no bf16 rounding left behind
        assert v.dtype == torch.float32 and torch.equal(v, before[k]), k


def test_the_choice_is_cached_per_machine_and_model_and_a_damaged_entry_is_measured_again(tmp_path, caplog):
    net = _net()
    first = cpu_encoder(net, "model-a", cache_dir=tmp_path, probe_seconds=QUICK)
    (entry_file,) = tmp_path.glob("*.json")
    assert "cached" not in first.reason and first.sha256 == "model-a"
    entry = json.loads(entry_file.read_text())
    assert entry["chosen"] == first.precision and entry["key"]["model"] == "model-a"
    assert (entry_file.with_suffix(".int8.onnx").is_file()) == (first.precision == "int8")
    again = cpu_encoder(net, "model-a", cache_dir=tmp_path, probe_seconds=QUICK)
    assert again.precision == first.precision and "cached" in again.reason
    cpu_encoder(net, "model-b", cache_dir=tmp_path, probe_seconds=QUICK)  # another model: measured apart
    assert len(list(tmp_path.glob("*.json"))) == 2
    entry_file.write_text("{not json")
    with caplog.at_level("WARNING", logger="rbpose.precision"):
        redone = cpu_encoder(net, "model-a", cache_dir=tmp_path, probe_seconds=QUICK)
    assert "cached" not in redone.reason and "damaged" in caplog.text
    assert json.loads(entry_file.read_text())["key"]["model"] == "model-a"  # rewritten whole


def test_forced_int8_keeps_its_quantised_model_and_a_damaged_one_is_quantised_again(tmp_path, caplog):
    net = _net()
    enc = cpu_encoder(net, "model-c", cache_dir=tmp_path, only="int8", probe_seconds=QUICK)
    (onnx_file,) = tmp_path.glob("*.int8.onnx")
    assert enc.precision == "int8" and "$RBPOSE_DTYPE" in enc.reason
    again = cpu_encoder(net, "model-c", cache_dir=tmp_path, only="int8", probe_seconds=QUICK)
    assert again.model_bytes == enc.model_bytes == onnx_file.read_bytes()
    onnx_file.write_bytes(b"\x00broken")
    with caplog.at_level("WARNING", logger="rbpose.precision"):
        redone = cpu_encoder(net, "model-c", cache_dir=tmp_path, only="int8", probe_seconds=QUICK)
    assert "damaged" in caplog.text and redone.precision in CANDIDATES  # measured instead, never an error


def test_loading_a_model_uses_the_measurement_unless_rbpose_dtype_forces(mustard_model, tmp_path, monkeypatch):
    monkeypatch.setenv("RBPOSE_ASSETS", str(tmp_path))
    monkeypatch.delenv("RBPOSE_DTYPE", raising=False)
    monkeypatch.delenv("RBPOSE_DEVICE", raising=False)
    enc = load_encoder(mustard_model)
    entry = json.loads(next((tmp_path / "precision").glob("*.json")).read_text())
    assert enc.precision == entry["chosen"] and "measured" in enc.reason
    assert entry["key"]["model"] == enc.sha256
    for name in ("bfloat16", "float32", "int8"):
        monkeypatch.setenv("RBPOSE_DTYPE", name)
        forced = load_encoder(mustard_model)
        assert forced.precision == name and "$RBPOSE_DTYPE" in forced.reason
    monkeypatch.setenv("RBPOSE_DTYPE", "int3")
    with pytest.raises(ValueError, match="RBPOSE_DTYPE must be one of"):
        load_encoder(mustard_model)
