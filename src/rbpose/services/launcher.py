"""Start and stop rbpose services as child processes, together: the launcher used by ``rbpose demo``,
``rbpose up`` and ``rbpose eval``.

Children are started with the ``spawn`` semantics of a fresh interpreter (never forked with a live session),
join the bus given by the environment (``RBPOSE_ZENOH_*``), die with their parent (``PR_SET_PDEATHSIG``, so a
``kill -9`` of the launcher leaves no orphans) and are stopped with SIGTERM, then SIGKILL after a grace period.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

log = logging.getLogger("rbpose.launcher")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def bus_env(endpoint: str, base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment that makes a child a peer of ``endpoint`` on loopback, multicast off."""
    env = dict(os.environ if base is None else base)
    env["RBPOSE_ZENOH_MODE"] = "peer"
    env["RBPOSE_ZENOH_CONNECT"] = endpoint
    env["RBPOSE_ZENOH_LISTEN"] = "tcp/127.0.0.1:0"
    env["RBPOSE_ZENOH_MULTICAST"] = "0"
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see services/cli.py
    env["PYTHONUNBUFFERED"] = "1"
    return env


class ProcessGroup:
    """Child processes started and stopped together. Use as a context manager."""

    def __init__(self, env: dict[str, str], log_dir: str | Path | None = None, echo: bool = True) -> None:
        self.env = env
        self.log_dir = Path(log_dir) if log_dir else None
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self.echo = echo
        self.procs: dict[str, subprocess.Popen] = {}
        self._threads: list[threading.Thread] = []
        self._logs: list[IO] = []

    def start(
        self, name: str, args: Sequence[str], env: dict[str, str] | None = None, cpu: int | None = None
    ) -> subprocess.Popen:
        """Start ``rbpose <args>`` as child ``name`` (output prefixed with the name, and logged to a file)."""
        cmd = [sys.executable, "-m", "rbpose.services.cli", *args]
        if cpu is not None and hasattr(os, "sched_setaffinity") and (os.cpu_count() or 1) > 1:
            cmd = ["taskset", "-c", str(cpu), *cmd] if _have("taskset") else cmd
        proc = subprocess.Popen(
            cmd,
            env=env or self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            preexec_fn=_die_with_parent,
            start_new_session=False,
        )
        self.procs[name] = proc
        logf = open(self.log_dir / f"{name}.log", "w") if self.log_dir else None
        if logf:
            self._logs.append(logf)
        t = threading.Thread(target=self._pump, args=(name, proc, logf), daemon=True)
        t.start()
        self._threads.append(t)
        return proc

    def _pump(self, name: str, proc: subprocess.Popen, logf: IO | None) -> None:
        for line in proc.stdout:
            if logf:
                logf.write(line)
                logf.flush()
            if self.echo:
                sys.stderr.write(f"[{name}] {line}")

    def alive(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def failed(self) -> list[str]:
        """Children that exited with a non-zero code."""
        return [n for n, p in self.procs.items() if p.poll() not in (None, 0)]

    def stop(self, name: str | None = None, grace_s: float = 5.0) -> None:
        """SIGTERM the children (or one), then SIGKILL those still running after ``grace_s``."""
        targets = [self.procs[name]] if name else list(self.procs.values())
        for p in targets:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.monotonic() + grace_s
        for p in targets:
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("pid %d did not stop in %.1f s: killing", p.pid, grace_s)
                p.kill()
                p.wait()

    def close(self) -> None:
        self.stop()
        for t in self._threads:
            t.join(timeout=2)
        for f in self._logs:
            f.close()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _have(tool: str) -> bool:
    return any((Path(d) / tool).is_file() for d in os.environ.get("PATH", "").split(os.pathsep))


def burn_cpu(fraction: float, period_s: float = 0.02) -> None:
    """Keep one core busy ``fraction`` of every ``period_s`` (spin, then sleep) until killed: a stand-in for
    another job on the machine (``rbpose demo --cpu-hog``). On a 2-core machine ``fraction`` 0.6 takes 30 % of
    the CPU."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"the hog's share of a core must be in (0, 1], got {fraction}")
    busy = fraction * period_s
    while True:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < busy:
            pass
        if fraction < 1.0:
            time.sleep(period_s - busy)


class CpuHog:
    """A child process that burns ``fraction`` of one core (pinned to the last core where it can be) while
    the context is open: the benchmark's "the machine made slower". ``fraction`` None or 0 starts nothing."""

    def __init__(self, fraction: float | None) -> None:
        if fraction is not None and not 0.0 <= fraction <= 1.0:
            raise ValueError(f"--cpu-hog must be in [0, 1] (a share of one core), got {fraction}")
        self.fraction = fraction or 0.0
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> CpuHog:
        if self.fraction > 0:
            cmd = [sys.executable, "-c", f"from rbpose.services.launcher import burn_cpu; burn_cpu({self.fraction!r})"]
            ncpu = os.cpu_count() or 1
            if ncpu > 1 and _have("taskset"):
                cmd = ["taskset", "-c", str(ncpu - 1), *cmd]
            self.proc = subprocess.Popen(cmd, preexec_fn=_die_with_parent)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
