"""The machine description that benchmark records and the precision probe's cache key are made of."""

from __future__ import annotations

from rbpose.common.machine import cpu_model_and_flags, machine_info, vector_isa


def test_the_strongest_extension_names_the_class_of_machine():
    assert vector_isa(frozenset({"avx2", "avx512f", "amx_tile", "amx_bf16"})) == "amx"
    assert vector_isa(frozenset({"avx2", "avx512f", "avx512_bf16"})) == "avx512_bf16"  # AMD Zen 4
    assert vector_isa(frozenset({"avx2", "avx512f"})) == "avx512"
    assert vector_isa(frozenset({"avx2", "fma"})) == "avx2"  # AMD EPYC before Zen 4
    assert vector_isa(frozenset()) == "baseline"


def test_this_machine_is_described_consistently():
    model, flags = cpu_model_and_flags()
    info = machine_info()
    assert info["cpu"] == model and info["cores"] >= 1 and info["isa"] == vector_isa(flags)
    assert info["amx"] == any(f.startswith("amx") for f in flags)
    assert set(info["vector_flags"]) <= flags
