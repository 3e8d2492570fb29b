"""Helpers for tests that open real Zenoh sessions on loopback."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rbpose.common.config import BusConfig


def hub_config(endpoint: str) -> BusConfig:
    """The rendezvous peer: listens on ``endpoint``, connects nowhere, multicast off."""
    return BusConfig(mode="peer", listen=(endpoint,), connect=(), multicast=False)


def peer_config(endpoint: str) -> BusConfig:
    """A peer joining through ``endpoint`` (listens on a free loopback port for gossip links)."""
    return BusConfig(mode="peer", listen=("tcp/127.0.0.1:0",), connect=(endpoint,), multicast=False)


def client_config(endpoint: str) -> BusConfig:
    return BusConfig(mode="client", listen=(), connect=(endpoint,), multicast=False)


def wait_until(pred: Callable[[], object], timeout: float = 10.0, step: float = 0.02, what: str | None = None):
    """Poll ``pred`` every ``step`` s until it is true; returns its (true) value, or its last value at the
    deadline ``timeout`` s. With ``what`` (a phrase naming the condition), a missed deadline raises an
    AssertionError "timed out after T s waiting for WHAT" instead.

    This is the suite's one polling loop and the one place in tests/ that sleeps on the wall clock without
    being on the allow-list of tests/test_suite_hygiene.py: ``timeout`` only bounds a failure (make it
    generous); a test waits on the condition itself, never on a fixed time.
    """
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if value := pred():
            return value
        time.sleep(step)
    value = pred()
    if not value and what is not None:
        raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
    return value


def wait_for_matching(*entities, timeout: float = 30.0, what: str | None = None) -> None:
    """Block until every one of ``entities`` has a matching remote counterpart: zenoh publishers and queriers
    (``matching_status``: a subscriber / queryable of their key is known to their session, so a put or get is
    routed to it), or ``rbpose.client.CameraClient`` s (``has_subscribers``: a GPU worker listens). Raises an
    AssertionError naming the keys still unmatched after ``timeout`` s."""

    def matched(e) -> bool:
        return bool(e.has_subscribers) if hasattr(e, "has_subscribers") else bool(e.matching_status.matching)

    def name(e) -> str:
        return f"camera {e.camera}" if hasattr(e, "has_subscribers") else str(e.key_expr)

    if not wait_until(lambda: all(matched(e) for e in entities), timeout):
        missing = ", ".join(name(e) for e in entities if not matched(e))
        raise AssertionError(f"timed out after {timeout:g} s waiting for {what or 'a matching subscriber'}: "
                             f"nothing matches {missing}")


class UpProcess:
    """An ``rbpose up`` child process (see :func:`rbpose_up`)."""

    def __init__(self, proc) -> None:
        self.proc = proc
        self.children: list = []

    def wait_started(self, n: int = 4, timeout: float = 30.0) -> bool:
        """Wait until it has ``n`` processes below it; remember them for the orphan check."""
        import psutil

        ok = wait_until(lambda: len(psutil.Process(self.proc.pid).children(recursive=True)) >= n, timeout)
        self.children = psutil.Process(self.proc.pid).children(recursive=True)
        return ok


def first_pose(poses, proc, timeout: float):
    """The first pose from the ``client.poses(...)`` stream ``poses`` within ``timeout`` s (None if none, or if
    ``proc`` ended first)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        got = poses.get(0.2)
        if got is not None:
            return got
    return None


def run_rbpose(*args: str, timeout: float = 120):
    """``rbpose ARGS`` (the console script's module) as a child process with the tests' environment (EGL, passive
    OpenMP waits); returns the ``subprocess.CompletedProcess`` with its output captured as text."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYOPENGL_PLATFORM="egl", OMP_WAIT_POLICY="PASSIVE")
    return subprocess.run([sys.executable, "-m", "rbpose.services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


@contextmanager
def rbpose_up(config, env: dict, logs=None) -> Iterator[UpProcess]:
    """``rbpose up --config config`` as a child process; on exit SIGTERM it and assert that none of the
    processes it had started (:meth:`UpProcess.wait_started`) is left behind."""
    import signal
    import subprocess
    import sys

    import psutil

    cmd = [sys.executable, "-m", "rbpose.services.cli", "up", "--config", str(config)]
    if logs is not None:
        cmd += ["--logs", str(logs)]
    up = UpProcess(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    try:
        yield up
    finally:
        up.proc.send_signal(signal.SIGTERM)
        try:
            up.proc.wait(30)
        except subprocess.TimeoutExpired:
            up.proc.kill()
    _, alive = psutil.wait_procs(up.children, timeout=15)
    assert not alive, [c.cmdline() for c in alive]
