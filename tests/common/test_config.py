"""The one config loader: defaults < file < environment < flags, and clear errors for bad settings."""

from __future__ import annotations

import argparse
import json

import pytest

from rbpose.common.config import (
    DEFAULT_ENDPOINT,
    BusConfig,
    ConfigError,
    add_bus_arguments,
    bus_config_from,
    bus_config_from_args,
    load_file,
)


def test_embedded_default_is_loopback_peer_without_multicast():
    cfg = bus_config_from(env={})
    assert cfg.mode == "peer" and cfg.connect == (DEFAULT_ENDPOINT,) and not cfg.multicast
    assert all(ep.startswith("tcp/127.0.0.1:") for ep in (*cfg.connect, *cfg.listen))
    z = json.loads(cfg.to_zenoh().get_json("transport/link/rx/max_message_size"))
    assert z == 64 << 20  # lowered from zenoh's 1 GiB to the largest legal frame


def test_precedence_file_env_flags(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("zenoh:\n  mode: client\n  connect: [tcp/10.0.0.1:7447]\n  shared_memory: false\n")
    data = load_file(f)
    assert bus_config_from(data, env={}).mode == "client"
    env = {"RBPOSE_ZENOH_CONNECT": "tcp/127.0.0.1:9000,tcp/127.0.0.1:9001", "RBPOSE_ZENOH_MODE": "peer"}
    cfg = bus_config_from(data, env=env)
    assert cfg.mode == "peer" and cfg.connect == ("tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001")
    assert cfg.shared_memory is False  # from the file, untouched by env
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    args = p.parse_args(["--config", str(f), "--mode", "router", "--listen", "tcp/127.0.0.1:7000"])
    cfg = bus_config_from_args(args)
    assert cfg.mode == "router" and cfg.listen == ("tcp/127.0.0.1:7000",)


@pytest.mark.parametrize(
    "text, problem",
    [
        ("zenoh:\n  mode: satellite\n", "mode"),
        ("zenoh:\n  connect: [localhost]\n", "endpoint"),
        ("zenoh:\n  colour: blue\n", "unknown"),
        ("zenoh: [1, 2]\n", "mapping"),
        ("- a\n- b\n", "mapping"),
        ("zenoh: {mode: peer\n", "YAML"),
    ],
)
def test_bad_files_give_clear_errors(tmp_path, text, problem):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=problem):
        bus_config_from(load_file(f), env={})


def test_bad_environment_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="RBPOSE_ZENOH_MULTICAST"):
        bus_config_from(env={"RBPOSE_ZENOH_MULTICAST": "maybe"})
    with pytest.raises(ConfigError, match="not JSON"):
        bus_config_from(env={"RBPOSE_ZENOH_JSON5": "{oops"})
    with pytest.raises(ConfigError, match="not found"):
        load_file(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="max_message_size"):
        BusConfig(max_message_size=10)
