"""docker/: compose.yaml and the Dockerfiles refer to real things (Docker itself cannot run here).

Checked: the compose file parses; every service runs a real ``rbpose`` subcommand whose own parser accepts its
flags; the environment variables are ones rbpose reads and give a client of the router; the GPU service reserves an
NVIDIA device; every Dockerfile ``COPY`` source exists in the repository.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import re
import shlex
from pathlib import Path

import pytest
import yaml

from rbpose.common import config as bus_config
from rbpose.services.cli import COMMANDS

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
DOCKERFILES = ("Dockerfile.cpu", "Dockerfile.gpu")
# Variables that rbpose does not read but its dependencies or the container runtime do.
FOREIGN_ENV = {"PYTHONUNBUFFERED", "PIP_NO_CACHE_DIR", "PIP_DISABLE_PIP_VERSION_CHECK", "PYOPENGL_PLATFORM",
               "OMP_WAIT_POLICY", "DEBIAN_FRONTEND", "NVIDIA_VISIBLE_DEVICES", "NVIDIA_DRIVER_CAPABILITIES", "PATH"}
# Modules that read the other RBPOSE_* variables (models / assets folders, encoder device).
OTHER_READERS = ("rbpose.common.paths", "rbpose.scene.assets", "rbpose.aae.model")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def _command(service: dict) -> list[str]:
    cmd = service["command"]
    return shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]


def _environment(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {str(k): str(v) for k, v in env.items()}


def _dockerfile_env(text: str) -> set[str]:
    names = set()
    for block in re.findall(r"^ENV\s+((?:.*\\\n)*.*)$", text, flags=re.M):
        names |= set(re.findall(r"([A-Z_][A-Z0-9_]*)=", block))
    return names


def test_services_run_real_rbpose_subcommands_with_accepted_flags(compose):
    services = compose["services"]
    assert {"router", "gpu-worker"} <= set(services)
    assert sum(1 for name in services if name.startswith("filter")) in (1, 2)
    for name, service in services.items():
        cmd = _command(service)
        assert cmd[0] == "rbpose", f"{name}: {cmd}"
        assert cmd[1] in COMMANDS, f"{name}: unknown subcommand {cmd[1]!r}"
        module = importlib.import_module(f"rbpose.services.{COMMANDS[cmd[1]][0]}")
        parser = argparse.ArgumentParser(prog=f"rbpose {cmd[1]}", exit_on_error=False)
        module.add_arguments(parser)
        try:
            parser.parse_args(cmd[2:])
        except (argparse.ArgumentError, SystemExit) as exc:
            pytest.fail(f"{name}: `{' '.join(cmd)}` is refused by its parser ({exc})")
        assert service["image"] in ("rbpose-cpu:latest", "rbpose-gpu:latest"), name
        assert (DOCKER / service["build"]["context"]).resolve() == REPO, name  # relative to compose.yaml
        assert service["build"]["dockerfile"] in {f"docker/{d}" for d in DOCKERFILES}, name
    assert _command(services["router"])[1] == "router"
    assert _command(services["gpu-worker"])[1] == "gpu-worker"
    assert services["gpu-worker"]["build"]["dockerfile"] == "docker/Dockerfile.gpu"


def test_clients_of_the_router_with_variables_rbpose_reads(compose):
    config_source = inspect.getsource(bus_config)
    other_sources = "\n".join(inspect.getsource(importlib.import_module(m)) for m in OTHER_READERS)
    router_port = _command(compose["services"]["router"])
    assert "tcp/0.0.0.0:7447" in router_port
    for name, service in compose["services"].items():
        env = _environment(service)
        for var in env:
            if var.startswith("RBPOSE_ZENOH_"):
                assert f'"{var}"' in config_source, f"{name}: {var} is not read by rbpose.common.config"
            elif var.startswith("RBPOSE_"):
                assert f'"{var}"' in other_sources, f"{name}: {var} is read by no rbpose module"
            else:
                assert var in FOREIGN_ENV, f"{name}: unexpected variable {var}"
        if name == "router":
            continue
        cfg = bus_config.bus_config_from(None, env=env)  # the real loader, fed the service's environment
        assert cfg.mode == "client" and cfg.connect == ("tcp/router:7447",), name
        assert cfg.multicast is False, name


def test_gpu_worker_reserves_an_nvidia_gpu(compose):
    devices = compose["services"]["gpu-worker"]["deploy"]["resources"]["reservations"]["devices"]
    assert any(d.get("driver") == "nvidia" and "gpu" in d.get("capabilities", []) for d in devices)
    assert "--device" in _command(compose["services"]["gpu-worker"])


@pytest.mark.parametrize("dockerfile", DOCKERFILES)
def test_dockerfile_copy_sources_exist(dockerfile):
    text = (DOCKER / dockerfile).read_text()
    copies = [line.split()[1:] for line in text.splitlines() if line.startswith("COPY ")]
    assert copies, f"{dockerfile} copies nothing"
    for args in copies:
        args = [a for a in args if not a.startswith("--")]
        assert len(args) >= 2, args
        for src in args[:-1]:
            assert (REPO / src).exists(), f"{dockerfile}: COPY source {src} is not in the repository"
    assert any(a.rstrip("/") == "src" for args in copies for a in args[:-1]), f"{dockerfile}: src/ not copied"
    assert re.search(r'torch==\$\{TORCH_VERSION\}', text) and "ARG TORCH_VERSION=2.13.0" in text
    assert "pyrender==0.1.45" in text and "libegl1" in text
    assert (DOCKER / f"{dockerfile}.dockerignore").is_file()


@pytest.mark.parametrize("dockerfile", DOCKERFILES)
def test_dockerfile_environment_is_known(dockerfile):
    config_source = inspect.getsource(bus_config)
    other_sources = "\n".join(inspect.getsource(importlib.import_module(m)) for m in OTHER_READERS)
    for var in _dockerfile_env((DOCKER / dockerfile).read_text()):
        if var.startswith("RBPOSE_"):
            assert f'"{var}"' in config_source + other_sources, f"{dockerfile}: {var} is read by no rbpose module"
        else:
            assert var in FOREIGN_ENV, f"{dockerfile}: unexpected variable {var}"
