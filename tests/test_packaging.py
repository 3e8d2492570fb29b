"""Packaging: everything is importable under the ``rbpose`` namespace and nothing generic is installed."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import subprocess
import sys

import pytest

from rbpose.services.cli import COMMANDS

SUBPACKAGES = ["proto", "common", "scene", "aae", "gpu_worker", "filter_worker", "services", "evaluation", "client"]


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackages_live_under_rbpose_only(name, tmp_path):
    assert importlib.util.find_spec(f"rbpose.{name}") is not None
    # Outside the repository, the bare names must not resolve to our folders.
    code = f"import importlib.util, sys; s = importlib.util.find_spec({name!r}); print(s.origin if s else None)"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    origin = out.stdout.strip()
    assert origin == "None" or "rbpose" not in origin and "/work/main/" not in origin, origin


def test_one_console_script():
    eps = [e for e in importlib.metadata.entry_points(group="console_scripts") if e.value.startswith("rbpose.")]
    assert [(e.name, e.value) for e in eps] == [("rbpose", "rbpose.services.cli:main")]


def test_every_command_has_help():
    for name in COMMANDS:
        out = subprocess.run([sys.executable, "-m", "rbpose.services.cli", name, "--help"], capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0 and "usage: rbpose" in out.stdout, (name, out.stderr[-500:])
