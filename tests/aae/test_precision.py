"""The encoder's measured CPU precision: the probe, the rule, the per-machine cache and $RBPOSE_DTYPE."""

from __future__ import annotations

import json

import pytest
import torch

from rbpose.aae.model import PROFILES, EncoderNet, load_encoder
from rbpose.aae.precision import AGREEMENT_MIN, SPEEDUP_MIN, choose_precision, cpu_precision, probe_cpu_precision


def _net() -> EncoderNet:
    torch.manual_seed(0)
    return EncoderNet(PROFILES["fast"]).requires_grad_(False)


def test_the_rule_takes_a_faster_candidate_only_when_it_agrees_and_pays():
    assert choose_precision({"float32": 1000.0, "bfloat16": 2000.0}, {"float32": 1.0, "bfloat16": 0.9999})[0] == \
        "bfloat16"
    assert choose_precision({"float32": 1000.0, "bfloat16": 1000.0 * SPEEDUP_MIN * 0.99},
                            {"float32": 1.0, "bfloat16": 0.9999})[0] == "float32"
    chosen, why = choose_precision({"float32": 1000.0, "bfloat16": 5000.0},
                                   {"float32": 1.0, "bfloat16": AGREEMENT_MIN - 0.01})
    assert chosen == "float32" and "refused" in why and "5,000" in why


def test_the_probe_measures_every_candidate_and_leaves_the_weights_exact():
    net = _net()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    probe = probe_cpu_precision(net, seconds=0.02)
    assert set(probe.rois_per_s) == {"float32", "bfloat16"} and min(probe.rois_per_s.values()) > 0
    assert probe.agreement["float32"] == pytest.approx(1.0, abs=1e-5)
    assert probe.agreement["bfloat16"] >= AGREEMENT_MIN  # bf16 is a usable precision for this network
    assert probe.dtype in (torch.float32, torch.bfloat16) and probe.machine["cores"] >= 1
    for k, v in net.state_dict().items():  # the probe worked on copies: no bf16 rounding left behind
        assert v.dtype == torch.float32 and torch.equal(v, before[k]), k


def test_the_choice_is_cached_per_machine_and_model_and_a_damaged_entry_is_measured_again(tmp_path, caplog):
    net = _net()
    first = cpu_precision(net, "model-a", cache_dir=tmp_path)
    files = list(tmp_path.glob("*.json"))
    assert len(files) == 1 and "cached" not in first.reason
    entry = json.loads(files[0].read_text())
    assert entry["chosen"] == first.chosen and entry["key"]["model"] == "model-a"
    again = cpu_precision(net, "model-a", cache_dir=tmp_path)
    assert again.chosen == first.chosen and again.rois_per_s == first.rois_per_s and "cached" in again.reason
    cpu_precision(net, "model-b", cache_dir=tmp_path)  # another model: measured apart
    assert len(list(tmp_path.glob("*.json"))) == 2
    files[0].write_text("{not json")
    with caplog.at_level("WARNING", logger="rbpose.precision"):
        redone = cpu_precision(net, "model-a", cache_dir=tmp_path)
    assert "cached" not in redone.reason and "damaged" in caplog.text
    assert json.loads(files[0].read_text())["key"]["model"] == "model-a"  # rewritten whole


def test_loading_a_model_uses_the_measurement_unless_rbpose_dtype_forces(mustard_model, tmp_path, monkeypatch):
    monkeypatch.setenv("RBPOSE_ASSETS", str(tmp_path))
    monkeypatch.delenv("RBPOSE_DTYPE", raising=False)
    monkeypatch.delenv("RBPOSE_DEVICE", raising=False)
    enc = load_encoder(mustard_model)
    entry = json.loads(next((tmp_path / "precision").glob("*.json")).read_text())
    assert str(enc.dtype) == f"torch.{entry['chosen']}" and "measured" in enc.reason
    assert entry["key"]["model"] == enc.sha256
    for name in ("bfloat16", "float32"):
        monkeypatch.setenv("RBPOSE_DTYPE", name)
        forced = load_encoder(mustard_model)
        assert str(forced.dtype) == f"torch.{name}" and "$RBPOSE_DTYPE" in forced.reason
    monkeypatch.setenv("RBPOSE_DTYPE", "int3")
    with pytest.raises(ValueError, match="RBPOSE_DTYPE must be one of"):
        load_encoder(mustard_model)
