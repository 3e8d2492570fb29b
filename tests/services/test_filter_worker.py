"""``rbpose filter-worker``'s settings: the compute budget's flag and file setting, and who turns it off."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from rbpose.services.filter_worker import _budget_fraction, budget_arguments, budget_value


def test_budget_flag_values():
    assert budget_value("0.6") == 0.6 and budget_value("OFF") == "off" and budget_value("none") == "off"
    for bad in ("0", "-1", "5", "fast", "nan"):
        with pytest.raises(argparse.ArgumentTypeError):
            budget_value(bad)


def test_budget_from_flag_then_file_then_default():
    assert _budget_fraction(None, {}) == 0.8
    assert _budget_fraction(None, {"budget_fraction": 0.5}) == 0.5
    assert _budget_fraction(None, {"budget_fraction": None}) is None
    assert _budget_fraction("off", {"budget_fraction": 0.5}) is None
    assert _budget_fraction(0.9, {"budget_fraction": "off"}) == 0.9


def test_lockstep_evaluation_turns_the_budget_off_real_time_keeps_the_default():
    assert budget_arguments(None, 0.0) == ["--budget", "off"]
    assert budget_arguments(None, 30.0) == []
    assert budget_arguments("0.5", 0.0) == ["--budget", "0.5"]


def test_a_bad_budget_is_refused_by_the_command_naming_it():
    r = subprocess.run([sys.executable, "-m", "rbpose.services.cli", "filter-worker", "--budget", "2x"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--budget" in r.stderr and "'2x'" in r.stderr, r.stderr
