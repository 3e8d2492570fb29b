"""Shared test fixtures: free loopback ports and Zenoh configs with multicast off (no mocks anywhere)."""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
# Test folders are packages (so equal file names in two folders do not clash); their helper modules
# (busutil, factories, aae_fixtures, ...) are also importable by plain name.
for _d in sorted((REPO / "tests").iterdir()):
    if _d.is_dir() and (_d / "__init__.py").is_file() and str(_d) not in sys.path:
        sys.path.insert(1, str(_d))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> str:
    """A fresh ``tcp/127.0.0.1:PORT`` endpoint for one test's rendezvous peer."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def bus_env(endpoint: str) -> dict[str, str]:
    """Environment for child processes joining the test's bus as peers of ``endpoint``."""
    env = dict(os.environ)
    env["RBPOSE_ZENOH_CONNECT"] = endpoint
    env["RBPOSE_ZENOH_LISTEN"] = "tcp/127.0.0.1:0"
    env["RBPOSE_ZENOH_MULTICAST"] = "0"
    return env


@pytest.fixture(scope="session")
def mustard_model(tmp_path_factory) -> Path:
    """The shipped 006_mustard_bottle model folder (a real trained encoder and codebook).

    If the shipped model is missing (a checkout without ``models/``), a small model is trained with the project's
    own ``rbpose train`` (fast; enough for plumbing tests, not for accuracy).
    """
    shipped = REPO / "src" / "rbpose" / "models" / "006_mustard_bottle"
    if (shipped / "codebook.npz").is_file() and (shipped / "encoder.pt").is_file():
        return shipped
    import subprocess

    out = tmp_path_factory.mktemp("models") / "006_mustard_bottle"
    subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "train", "--object", "006_mustard_bottle", "--iters", "30",
         "--views", "200", "--spacing", "20", "--out", str(out), "--threads", "1", "--no-progress"],
        check=True,
    )
    return out
