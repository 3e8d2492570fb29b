"""The launcher's CPU hog (``rbpose demo --cpu-hog``): it really takes its share of a core, and dies with the
context."""

from __future__ import annotations

import time

import psutil
import pytest
from busutil import wait_until

from rbpose.services.launcher import CpuHog


def test_the_hog_burns_its_share_of_a_core_and_is_gone_after():
    with CpuHog(0.5) as hog:
        assert hog.proc is not None
        p = psutil.Process(hog.proc.pid)

        def cpu_s() -> float:
            return sum(p.cpu_times()[:2])

        assert wait_until(lambda: cpu_s() > 0.05, 20), "the hog never ran"  # past the interpreter's start-up
        c0, t0 = cpu_s(), time.monotonic()
        assert wait_until(lambda: cpu_s() - c0 >= 0.5, 20), "the hog burns nothing"
        share = (cpu_s() - c0) / (time.monotonic() - t0)
    # half of one core, never all of it (a loaded machine gives it less, never more)
    assert share < 0.85, share
    assert hog.proc.poll() is not None


def test_no_share_starts_nothing_and_a_share_outside_0_1_is_refused():
    with CpuHog(0.0) as hog:
        assert hog.proc is None
    with CpuHog(None) as hog:
        assert hog.proc is None
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="share of one core"):
            CpuHog(bad)
