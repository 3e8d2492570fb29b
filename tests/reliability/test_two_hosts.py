"""Two hosts for real, on one machine: two network namespaces joined by a veth pair, a router in each, meshed
over the veth addresses (a private /30 that exists only inside the namespaces), each host started with
``rbpose up`` from ``examples/two_hosts/``. Host A: router, camera (JPEG 90), filter worker, track and a
consumer; host B: router and the GPU worker. Poses reach A; the link is cut for 2 s; the track goes ``stale``
and resumes, no process dies and none is added, file descriptors stay about where they were. Plain and mutual
TLS. Where ``ip netns`` is not permitted the namespace tests skip, saying so.

The meshed-routers ACL check (``test_meshed_tls_routers_...``) needs no namespace: two routers on loopback.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import psutil
import pytest
import yaml
from busutil import wait_until
from conftest import REPO, free_port

from rbpose.common.bus import data_publisher, frame_publisher, open_session
from rbpose.common.config import bus_config_from, load_file
from rbpose.proto import keys

EXAMPLES = REPO / "examples" / "two_hosts"
MAKE_CERTS = REPO / "examples" / "secure" / "make_certs.sh"
CONSUMER = Path(__file__).with_name("two_hosts_consumer.py")
ADDR_A, ADDR_B = "10.231.0.1", "10.231.0.2"  # host A's address is the one in examples/two_hosts/host_b*.yaml
PREFIX = "rbp2h"  # namespaces rbp2h-a-<pid>, rbp2h-b-<pid>; veths rbp2ha<pid>, rbp2hb<pid>
CUT_S = 2.0
ROLES = ("camera", "gpu", "filter", "client", "consumer", "monitor")


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _make_certs(out: Path) -> None:
    env = dict(os.environ, ROUTER_HOSTS=f"localhost 127.0.0.1 {ADDR_A}")
    subprocess.run(["bash", str(MAKE_CERTS), str(out), *ROLES], check=True, capture_output=True, env=env)


def _ns_pids(ns: str) -> list[int]:
    r = _ip("netns", "pids", ns)
    return [int(p) for p in r.stdout.split()] if r.returncode == 0 else []


def _kill_namespace(ns: str) -> None:
    """SIGKILL what still runs in ``ns`` (only this test's processes run there), then delete it."""
    for pid in _ns_pids(ns):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    wait_until(lambda: not _ns_pids(ns), timeout=10)
    _ip("netns", "del", ns)


def _sweep_stale_namespaces() -> None:
    """Namespaces left by an earlier run of this test that was killed (its pid is gone)."""
    r = _ip("netns", "list")
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        parts = name.split("-")
        if len(parts) == 3 and parts[0] == PREFIX and parts[2].isdigit() and not psutil.pid_exists(int(parts[2])):
            _kill_namespace(name)


@dataclass
class Hosts:
    """Two namespaces joined by a veth pair: host A (``ADDR_A``) and host B (``ADDR_B``)."""

    a: str
    b: str
    veth_a: str
    veth_b: str
    procs: list[subprocess.Popen] = field(default_factory=list)

    def popen(self, ns: str, argv: list[str], env: dict[str, str], **kw) -> subprocess.Popen:
        """Start ``argv`` inside namespace ``ns`` (``ip netns exec`` execs it: the pid is the process's)."""
        p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], env=env, **kw)
        self.procs.append(p)
        return p

    def link(self, up: bool) -> None:
        r = _ip("-n", self.a, "link", "set", self.veth_a, "up" if up else "down")
        assert r.returncode == 0, r.stderr


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    if sys.platform != "linux" or shutil.which("ip") is None:
        pytest.skip("needs Linux and the ip command (iproute2)")
    _sweep_stale_namespaces()
    pid = os.getpid()
    h = Hosts(f"{PREFIX}-a-{pid}", f"{PREFIX}-b-{pid}", f"{PREFIX}a{pid}", f"{PREFIX}b{pid}")
    r = _ip("netns", "add", h.a)
    if r.returncode != 0:
        pytest.skip(f"ip netns is not permitted here ({r.stderr.strip()}): the two-host test needs root")
    try:
        setup = [
            ("netns", "add", h.b),
            ("link", "add", h.veth_a, "type", "veth", "peer", "name", h.veth_b),
            ("link", "set", h.veth_a, "netns", h.a),
            ("link", "set", h.veth_b, "netns", h.b),
            ("-n", h.a, "addr", "add", f"{ADDR_A}/30", "dev", h.veth_a),
            ("-n", h.b, "addr", "add", f"{ADDR_B}/30", "dev", h.veth_b),
            ("-n", h.a, "link", "set", "lo", "up"),
            ("-n", h.b, "link", "set", "lo", "up"),
            ("-n", h.a, "link", "set", h.veth_a, "up"),
            ("-n", h.b, "link", "set", h.veth_b, "up"),
        ]
        for cmd in setup:
            r = _ip(*cmd)
            if r.returncode != 0:
                pytest.skip(f"could not build the two-host network (ip {' '.join(cmd)}: {r.stderr.strip()})")
        yield h
    finally:
        for p in h.procs:  # rbpose up stops its services on SIGTERM
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in h.procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for ns in (h.a, h.b):
            _kill_namespace(ns)
        _ip("link", "del", h.veth_a)  # gone with its namespace; this is for a half-built network


class PoseLog:
    """The consumer's JSON lines, read by a thread: ``[(t_monotonic, status, frame_id)]``."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.ready = threading.Event()
        self.lock = threading.Lock()
        self.poses: list[tuple[float, str, int]] = []
        self.published: list[tuple[float, float]] = []  # (published, arrived), monotonic s
        self.why: list[dict] = []  # per pose, what a failure prints of it (see two_hosts_consumer.py)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                d = json.loads(line)
            except ValueError:
                continue
            if d.get("ready"):
                self.ready.set()
            elif d.get("track") == "t1":
                published = d["t"] - (d["wall_ns"] - d["publish_ns"]) / 1e9
                with self.lock:
                    self.poses.append((d["t"], d["status"], d["frame_id"]))
                    self.published.append((published, d["t"]))
                    self.why.append(d.get("why", {}))

    def last(self, n: int = 10) -> list[tuple]:
        """The last ``n`` poses with what the consumer said of them, for a failure's message."""
        with self.lock:
            return [(*p, w) for p, w in zip(self.poses[-n:], self.why[-n:], strict=True)]

    def between(self, t0: float, t1: float = float("inf")) -> list[tuple[float, str, int]]:
        with self.lock:
            return [p for p in self.poses if t0 <= p[0] < t1]

    def first_ok_after(self, t0: float) -> float | None:
        ok = [p[0] for p in self.between(t0) if p[1] == "ok"]
        return ok[0] if ok else None

    def steady_after(self, t0: float, n: int = 5) -> float | None:
        """Arrival of the first of ``n`` consecutive ``ok`` poses after ``t0``."""
        run: list[float] = []
        for t, status, _ in self.between(t0):
            run = [*run, t] if status == "ok" else []
            if len(run) >= n:
                return run[0]
        return None


def _log_tails(tmp_path: Path, n: int = 12) -> str:
    """The last ``n`` lines of every service log of both hosts, for a failure's message (tmp_path is gone in CI)."""
    out = []
    for f in sorted(tmp_path.glob("logs-*/*")):
        if f.is_file():
            lines = f.read_text(errors="replace").splitlines()[-n:]
            out.append(f"--- {f.parent.name}/{f.name}\n" + "\n".join(lines))
    return "\n".join(out)


def _services(ups: list[subprocess.Popen]) -> dict[int, psutil.Process]:
    """Every process below the ``rbpose up`` processes (routers, workers, camera), by pid."""
    out: dict[int, psutil.Process] = {}
    for up in ups:
        for c in psutil.Process(up.pid).children(recursive=True):
            out[c.pid] = c
    return out


def _fds(procs: dict[int, psutil.Process]) -> dict[int, int]:
    return {pid: p.num_fds() for pid, p in procs.items()}


def _deployment(tmp_path: Path, tls: bool) -> tuple[Path, Path]:
    """The example files of host A and B, copied (with certificates for TLS) into ``tmp_path``."""
    suffix = "_tls" if tls else ""
    for host in ("a", "b"):
        shutil.copy(EXAMPLES / f"host_{host}{suffix}.yaml", tmp_path / f"host_{host}{suffix}.yaml")
    if tls:
        _make_certs(tmp_path / "certs")
    return tmp_path / f"host_a{suffix}.yaml", tmp_path / f"host_b{suffix}.yaml"


@pytest.mark.slow
@pytest.mark.parametrize("tls", [False, True], ids=["plain", "mtls"])
def test_two_hosts_survive_a_2s_link_cut(hosts, tls, tmp_path, mustard_model, record_property):
    if tls and shutil.which("openssl") is None:
        pytest.skip("needs the openssl CLI")
    cfg_a, cfg_b = _deployment(tmp_path, tls)
    assert f"{ADDR_A}:7447" in cfg_b.read_text()  # host B's router dials host A over the veth
    env = {k: v for k, v in os.environ.items() if not k.startswith("RBPOSE_ZENOH_") and k != "RBPOSE_CONFIG"}
    env.update(RBPOSE_MODELS=str(mustard_model.parent), PYTHONUNBUFFERED="1")
    py = [sys.executable, "-m", "rbpose.services.cli"]
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    ups = [
        hosts.popen(hosts.a, [*py, "up", "--config", str(cfg_a), "--logs", str(tmp_path / "logs-a")], env, **quiet),
        hosts.popen(hosts.b, [*py, "up", "--config", str(cfg_b), "--logs", str(tmp_path / "logs-b")], env, **quiet),
    ]
    consumer = hosts.popen(hosts.a, [sys.executable, str(CONSUMER), "--config", str(cfg_a)], env,
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    log = PoseLog(consumer)
    assert log.ready.wait(60), "the consumer did not join host A's router"

    # poses reach host A: the camera's frames crossed to the GPU worker on B, its replies came back
    assert wait_until(lambda: len([p for p in log.between(0) if p[1] == "ok"]) >= 10, timeout=300, step=0.5), (
        f"no tracking across the hosts: {log.last(5)}\n{_log_tails(tmp_path)}"
    )
    time.sleep(3.0)  # all services up and steady
    services = _services(ups)
    assert len(services) == 5, [p.cmdline() for p in services.values()]  # 2 routers, camera, filter, GPU worker
    fds_before = _fds(services)

    t_down = time.monotonic()
    hosts.link(up=False)
    time.sleep(CUT_S)
    t_up = time.monotonic()
    hosts.link(up=True)
    assert wait_until(lambda: log.first_ok_after(t_up) is not None, timeout=60, step=0.05), (
        f"tracking did not resume within 60 s of the link coming back: {log.last()}\n{_log_tails(tmp_path)}"
    )
    resume_s = log.first_ok_after(t_up) - t_up
    wait_until(lambda: log.steady_after(t_up) is not None, timeout=30, step=0.1)
    steady = log.steady_after(t_up)
    time.sleep(3.0)

    # After the replies in flight when the link went down, no reply crosses until it is back; the filter on A
    # gives each request up after its reply limit and publishes the frame predicted: stale, until the resume.
    cut = log.between(t_down + 0.5, t_up)
    assert "ok" not in {s for _, s, _ in cut}, cut
    during = log.between(t_down + 0.5, t_up + resume_s)
    assert "stale" in {s for _, s, _ in during}, during
    assert all(p.is_running() for p in services.values()), "a service died"
    assert all(up.poll() is None for up in ups) and consumer.poll() is None
    after = _services(ups)
    assert set(after) == set(services), "processes were added or replaced"
    fds_after = _fds(after)
    for pid, n in fds_before.items():  # the cut was survived on the same links: no descriptor leak
        assert fds_after[pid] <= n + 16, (services[pid].cmdline(), n, fds_after[pid])
    with log.lock:  # poses the filter published while the link was down, and when they reached the consumer
        held = [(p, a) for p, a in log.published if t_down + 0.5 <= p < t_up]
    result = {
        "variant": "mtls" if tls else "plain",
        "resume_s": round(resume_s, 3),
        "steady_5_ok_s": None if steady is None else round(steady - t_up, 3),
        "poses_during_cut": len(cut),
        "stale_until_resume": sum(1 for _, st, _ in during if st == "stale"),
        "published_during_cut": len(held),
        "their_max_delivery_s": round(max((a - p for p, a in held), default=0.0), 3),
        "processes_before_after": [len(services), len(after)],
        "fds_before": sum(fds_before.values()),
        "fds_after": sum(fds_after.values()),
    }
    for k, v in result.items():
        record_property(k, v)
    print(f"two-hosts: {json.dumps(result)}")


# ------------------------------------------------------------------------------------- meshed routers and ACL


def _mesh(d: Path, with_router_role: bool) -> dict[str, int]:
    """Routers of host A and B from the TLS examples, meshed on loopback; what crosses between their clients."""
    a, b = load_file(d / "host_a_tls.yaml"), load_file(d / "host_b_tls.yaml")
    if not with_router_role:
        for cfg in (a, b):
            del cfg["security"]["access_control"]["router"]
    pa, pb = free_port(), free_port()

    def router(data: dict, listen: int, connect: tuple[str, ...]):
        cfg = bus_config_from(data, env={}, base_dir=d, role="router")
        return open_session(cfg.with_overrides(mode="router", listen=(f"tls/localhost:{listen}",), connect=connect))

    def client(data: dict, role: str, port: int):
        cfg = bus_config_from(data, env={}, base_dir=d, role=role)
        return open_session(cfg.with_overrides(connect=(f"tls/localhost:{port}",)))

    opened = [router(a, pa, ())]
    opened.append(router(b, pb, (f"tls/localhost:{pa}",)))
    try:
        camera, filt, monitor = (client(a, r, pa) for r in ("camera", "filter", "monitor"))
        gpu = client(b, "gpu", pb)
        opened += [camera, filt, monitor, gpu]
        seen = {"frames": 0, "status": 0}

        def count(what: str):
            return lambda _sample: seen.__setitem__(what, seen[what] + 1)

        held = [  # declarations live as long as their objects
            gpu.declare_subscriber(keys.ALL_FRAMES, count("frames")),
            gpu.declare_queryable(keys.score("g0"), lambda q: q.reply(q.key_expr, b"scored")),
            gpu.liveliness().declare_token(keys.alive("gpu", "g0")),
            monitor.declare_subscriber(keys.ALL_WORKER_STATUS, count("status")),
        ]
        frames, status = frame_publisher(camera, keys.frame("cam0")), data_publisher(gpu, keys.worker_status("g0"))

        def crossed() -> bool:
            frames.put(b"f" * 50_000)
            status.put(b"s")
            return seen["frames"] > 0 and seen["status"] > 0

        wait_until(crossed, timeout=5.0, step=0.1)
        replies = [r.ok.payload.to_bytes() for r in filt.get(keys.score("g0"), payload=b"q", timeout=2.0) if r.ok]
        alive = [r.ok for r in filt.liveliness().get(keys.alive_all("gpu"), timeout=1.0) if r.ok]
        del held
        return {**seen, "replies": replies.count(b"scored"), "alive": len(alive)}
    finally:
        for s in reversed(opened):
            s.close()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")
def test_meshed_tls_routers_forward_between_hosts_only_with_the_router_role(tmp_path):
    """Each router's ACL denies by default: without the ``router`` role for the other router's certificate,
    nothing crosses between two meshed hosts; with it, frames, score queries and replies, liveliness and status
    do (and each router still holds its own clients to their roles)."""
    _deployment(tmp_path, tls=True)
    crossed = _mesh(tmp_path, with_router_role=True)
    assert crossed["frames"] > 0 and crossed["status"] > 0, crossed
    assert crossed["replies"] == 1 and crossed["alive"] == 1, crossed
    blocked = _mesh(tmp_path, with_router_role=False)
    assert blocked == {"frames": 0, "status": 0, "replies": 0, "alive": 0}, blocked


def test_two_host_examples_plan_a_router_each_meshed_over_the_link():
    from rbpose.services.up import plan

    for suffix in ("", "_tls"):
        a = yaml.safe_load((EXAMPLES / f"host_a{suffix}.yaml").read_text())
        b = yaml.safe_load((EXAMPLES / f"host_b{suffix}.yaml").read_text())
        proto = "tls" if suffix else "tcp"
        names_a = [n for n, _ in plan(a, "a.yaml")]
        names_b = [n for n, _ in plan(b, "b.yaml")]
        assert names_a == ["router", "filter0", "camera-cam0"] and names_b == ["router", "gpu"]
        router_b = dict(plan(b, "b.yaml"))["router"]
        assert router_b[router_b.index("--connect") + 1] == f"{proto}/{ADDR_A}:7447"
        assert "--connect" not in dict(plan(a, "a.yaml"))["router"]
        assert a["cameras"][0]["jpeg"] == 90 and a["zenoh"]["shared_memory"] is False
        if suffix:
            assert a["security"]["access_control"]["router"] == ["router"] == b["security"]["access_control"]["router"]
