"""Mutual TLS and the router's access control, with real zenoh sessions on loopback (no mocks).

Certificates are made by ``examples/secure/make_certs.sh`` (the openssl CLI) in a temporary folder; the router
and the services are opened from the example config files in ``examples/secure/``, on a free port, so the
examples cannot rot. Every "refused" or "denied" check sits next to the same action by an authorised session
succeeding, so a broken setup cannot pass by delivering nothing at all.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from busutil import wait_until
from conftest import REPO, free_port

from rbpose.common.bus import LivelinessWatcher, data_publisher, frame_publisher, open_session
from rbpose.common.config import BusConfig, ConfigError, bus_config_from, load_file
from rbpose.common.security import (
    ROLE_GRANTS,
    CertificateFileError,
    SecurityConfigError,
    SecuritySpec,
    access_control,
    security_spec_from,
    zenoh_settings,
)
from rbpose.proto import keys

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")

EXAMPLES = REPO / "examples" / "secure"
ROLES = ("camera", "gpu", "filter", "client", "consumer", "monitor")
REFUSE_MS = 1000  # how long a refused session keeps trying before zenoh.open gives up


def make_certs(out: Path, *names: str) -> None:
    subprocess.run(["bash", str(EXAMPLES / "make_certs.sh"), str(out), *names], check=True, capture_output=True)


@pytest.fixture(scope="module")
def deployment(tmp_path_factory) -> Path:
    """A copy of examples/secure/*.yaml with its certs/ made; plus rogue/: a second CA and its certificates."""
    d = tmp_path_factory.mktemp("secure")
    for f in EXAMPLES.glob("*.yaml"):
        shutil.copy(f, d / f.name)
    make_certs(d / "certs", *ROLES)
    make_certs(d / "rogue", "camera")
    return d


def config_of(deployment: Path, name: str, endpoint: str, **extra) -> BusConfig:
    """The example config ``name``.yaml, moved onto ``endpoint``; a client gives up after REFUSE_MS."""
    cfg = bus_config_from(load_file(deployment / f"{name}.yaml"), env={}, base_dir=deployment)
    if cfg.mode == "router":
        return cfg.with_overrides(listen=(endpoint,))
    fail_fast = {"connect/timeout_ms": {"client": REFUSE_MS}, "connect/exit_on_failure": {"client": True}}
    return cfg.with_overrides(connect=(endpoint,), extra={**cfg.extra, **fail_fast, **extra})


@pytest.fixture(scope="module")
def router(deployment) -> Iterator[str]:
    """A router from examples/secure/router.yaml on a free ``tls/localhost`` port; yields the endpoint."""
    endpoint = f"tls/localhost:{free_port()}"
    s = open_session(config_of(deployment, "router", endpoint))
    try:
        yield endpoint
    finally:
        s.close()


@pytest.fixture
def as_role(deployment, router) -> Iterator:
    """``as_role("camera")``: a session with that role's certificate, client of the router; closed after."""
    opened: list[zenoh.Session] = []

    def open_as(role: str) -> zenoh.Session:
        s = open_session(config_of(deployment, role, router))
        opened.append(s)
        return s

    yield open_as
    for s in opened:
        s.close()


class Inbox:
    """Payloads received by a subscriber, thread-safe."""

    def __init__(self, s: zenoh.Session, key_expr: str) -> None:
        self._lock = threading.Lock()
        self.items: list[bytes] = []
        self.sub = s.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(sample.payload.to_bytes())

    def has(self, payload: bytes) -> bool:
        with self._lock:
            return payload in self.items


def put_until_received(pub: zenoh.Publisher, inbox: Inbox, payload: bytes, timeout: float = 5.0) -> bool:
    """Publish ``payload`` every 50 ms until ``inbox`` has it (declarations take a moment to propagate)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pub.put(payload)
        if wait_until(lambda: inbox.has(payload), timeout=0.05, step=0.01):
            return True
    return inbox.has(payload)


def forged_alongside(forged: list[tuple[zenoh.Publisher, bytes]], controls: list[tuple[zenoh.Publisher, Inbox]],
                     rounds: int = 10) -> None:
    """``rounds`` times: put every forged payload, then a fresh control payload by each authorised publisher, and
    wait until each control reaches its inbox. A forged payload so gets every chance an authorised one took on the
    same keys: were it let through, it would arrive alongside (asserted by the caller, no time is assumed)."""
    assert controls
    for k in range(rounds):
        for pub, payload in forged:
            pub.put(payload)
        for j, (pub, inbox) in enumerate(controls):
            control = f"control-{j}-{k}".encode()
            pub.put(control)
            wait_until(lambda inbox=inbox, control=control: inbox.has(control), 10,
                       what=f"the authorised {control!r} on {pub.key_expr}")


class ScoreServer:
    """A stand-in GPU worker queryable on ``gpu/<worker>/score`` answering b"ok"; ``seen``: query payloads."""

    def __init__(self, s: zenoh.Session, worker: str) -> None:
        self.seen: list[bytes] = []
        self.queryable = s.declare_queryable(keys.score(worker), self._on_query)

    def _on_query(self, q: zenoh.Query) -> None:
        self.seen.append(b"" if q.payload is None else q.payload.to_bytes())
        q.reply(q.key_expr, b"ok")


def ask(s: zenoh.Session, key: str, payload: bytes, timeout: float = 1.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in s.get(key, payload=payload, timeout=timeout) if r.ok is not None]


# --------------------------------------------------------------------------------------------- authorised flow


def test_authorised_roles_work_end_to_end_through_the_router(as_role):
    camera, gpu, filt, client, consumer = (as_role(r) for r in ("camera", "gpu", "filter", "client", "consumer"))
    gpu_token = gpu.liveliness().declare_token(keys.alive("gpu", "g0"))
    frames = Inbox(gpu, keys.ALL_FRAMES)
    scores = ScoreServer(gpu, "g0")
    assert put_until_received(frame_publisher(camera, keys.frame("cam0")), frames, b"frame-1"), "frame not routed"

    infos, commands = Inbox(filt, keys.ALL_FRAME_INFOS), Inbox(filt, keys.ALL_TRACK_COMMANDS)
    assert put_until_received(data_publisher(camera, keys.frame_info("cam0")), infos, b"info-1")
    assert put_until_received(data_publisher(client, keys.track_command("t1"), reliable_block=True), commands, b"go")

    # the filter finds the worker by liveliness (with history) and queries it
    watcher = LivelinessWatcher(filt, "gpu")
    assert watcher.wait_for(1, timeout=5.0) == ["g0"]
    assert wait_until(lambda: ask(filt, keys.score("g0"), b"q-filter") == [b"ok"], timeout=5.0)
    assert b"q-filter" in scores.seen

    poses = Inbox(consumer, keys.ALL_POSES)
    assert put_until_received(data_publisher(filt, keys.pose("t1")), poses, b"pose-1")
    watcher.close()
    gpu_token.undeclare()


# ---------------------------------------------------------------------------------------------- access control


def test_consumer_certificate_cannot_publish_frames(as_role):
    camera, gpu, consumer = as_role("camera"), as_role("gpu"), as_role("consumer")
    frames = Inbox(gpu, keys.ALL_FRAMES)
    forged = frame_publisher(consumer, keys.frame("cam0"))
    real = frame_publisher(camera, keys.frame("cam0"))
    assert put_until_received(real, frames, b"real"), "the authorised route does not carry frames"
    # authorised frames on the same key arrive, each published after a forged one
    forged_alongside([(forged, b"forged")], [(real, frames)])
    assert not frames.has(b"forged"), "a consumer's frame reached the GPU worker"


def test_consumer_certificate_cannot_query_gpu_workers(as_role):
    gpu, filt, consumer = as_role("gpu"), as_role("filter"), as_role("consumer")
    scores = ScoreServer(gpu, "g1")
    assert wait_until(lambda: ask(filt, keys.score("g1"), b"from-filter") == [b"ok"], timeout=5.0)
    assert ask(consumer, keys.score("g1"), b"from-consumer") == []
    assert ask(consumer, f"{keys.PREFIX}/gpu/*/score", b"from-consumer-wild") == []
    assert ask(consumer, f"{keys.PREFIX}/**", b"from-consumer-all") == []
    assert not any(q.startswith(b"from-consumer") for q in scores.seen), "a consumer's query reached the worker"


def test_consumer_receives_poses_but_no_frames_even_with_a_wildcard(as_role):
    camera, filt, consumer, wide = as_role("camera"), as_role("filter"), as_role("consumer"), as_role("consumer")
    everything = Inbox(consumer, f"{keys.PREFIX}/**")
    only_frames = Inbox(consumer, keys.ALL_FRAMES)
    poses = Inbox(consumer, keys.ALL_POSES)
    # A declaration wider than the grant is refused as a whole (zenoh checks that a rule *includes* it), so a
    # session that subscribes only to ``**`` gets nothing, not even poses. (In ``consumer`` the ``**``
    # subscriber does see poses: the session hands the samples that its allowed pose subscriber brings in to
    # every local subscriber that matches.)
    wide_only = Inbox(wide, f"{keys.PREFIX}/**")
    monitor_frames = Inbox(as_role("monitor"), keys.ALL_FRAMES)  # control: a monitor may see frames
    frame_pub, pose_pub = frame_publisher(camera, keys.frame("cam0")), data_publisher(filt, keys.pose("t9"))
    assert put_until_received(frame_pub, monitor_frames, b"frame-x")
    assert put_until_received(pose_pub, poses, b"pose-x")
    # More frames and poses, each round until the monitor has the frame and the consumer the pose: the router
    # hands a frame to every subscriber it lets through at once.
    forged_alongside([], [(frame_pub, monitor_frames), (pose_pub, poses)])
    frames_seen = [i for i in [*only_frames.items, *everything.items] if i.startswith((b"frame", b"control-0"))]
    assert not frames_seen, "a consumer received a frame"
    assert wide_only.items == [], "a subscription to rbpose/@v1/** was let through"


def test_gpu_certificate_cannot_publish_poses_or_track_commands(as_role):
    gpu, filt, client, consumer = as_role("gpu"), as_role("filter"), as_role("client"), as_role("consumer")
    poses, commands = Inbox(consumer, keys.ALL_POSES), Inbox(filt, keys.ALL_TRACK_COMMANDS)
    forged_pose, forged_cmd = data_publisher(gpu, keys.pose("t2")), data_publisher(gpu, keys.track_command("t2"))
    real_pose, real_cmd = data_publisher(filt, keys.pose("t2")), data_publisher(client, keys.track_command("t2"))
    assert put_until_received(real_pose, poses, b"pose")
    assert put_until_received(real_cmd, commands, b"cmd")
    forged_alongside([(forged_pose, b"forged-pose"), (forged_cmd, b"forged-cmd")],
                     [(real_pose, poses), (real_cmd, commands)])
    assert not poses.has(b"forged-pose") and not commands.has(b"forged-cmd")


def test_a_role_cannot_declare_another_roles_liveliness_token(as_role):
    gpu, filt, consumer, monitor = as_role("gpu"), as_role("filter"), as_role("consumer"), as_role("monitor")
    fake = consumer.liveliness().declare_token(keys.alive("gpu", "impostor"))
    # A token the consumer may declare, after the fake one: once the router has passed it on, it has had the
    # fake one (declarations of one session reach it in order), and would hand that to every later watcher.
    mine = consumer.liveliness().declare_token(keys.alive("consumer", "c-sentinel"))
    real = gpu.liveliness().declare_token(keys.alive("gpu", "g2"))
    consumers = LivelinessWatcher(monitor, "consumer")
    wait_until(lambda: "c-sentinel" in consumers.alive(), 10, what="the consumer's own token at the monitor")
    watchers = [LivelinessWatcher(filt, "gpu"), LivelinessWatcher(monitor, "gpu")]
    for w in watchers:
        wait_until(lambda w=w: "g2" in w.alive(), 10, what="the GPU worker's token at the filter and the monitor")
    for w in watchers:
        assert "impostor" not in w.alive(), "a consumer posed as a GPU worker"
        w.close()
    consumers.close()
    fake.undeclare()
    mine.undeclare()
    real.undeclare()


# ------------------------------------------------------------------------------------------------------ TLS


def test_certificate_of_another_ca_is_refused(deployment, router, as_role):
    as_role("camera")  # control: the genuine camera certificate connects
    rogue = deployment / "rogue"
    cfg = config_of(deployment, "camera", router)
    forged = cfg.with_overrides(
        security=SecuritySpec(ca=cfg.security.ca, cert=str(rogue / "camera.pem"), key=str(rogue / "camera.key"))
    )
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_session(forged).close()
    assert time.monotonic() - t0 < 30.0  # refused, not hung until a long default timeout


def test_router_with_a_certificate_of_another_ca_is_not_trusted(deployment):
    rogue = deployment / "rogue"
    endpoint = f"tls/localhost:{free_port()}"
    impostor = BusConfig(
        mode="router",
        listen=(endpoint,),
        connect=(),
        security=SecuritySpec(ca=str(rogue / "ca.pem"), cert=str(rogue / "router.pem"), key=str(rogue / "router.key")),
    )
    with open_session(impostor):
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            open_session(config_of(deployment, "camera", endpoint)).close()


def test_plain_tcp_and_certificate_less_sessions_are_refused(deployment, router, as_role):
    as_role("consumer")  # control
    fail_fast = {"connect/timeout_ms": {"client": REFUSE_MS}, "connect/exit_on_failure": {"client": True}}
    plain = BusConfig(mode="client", connect=(router.replace("tls/", "tcp/"),), listen=(), extra=fail_fast)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_session(plain).close()
    ca = str(deployment / "certs" / "ca.pem")
    no_cert = BusConfig(
        mode="client", connect=(router,), listen=(), extra={**fail_fast, "transport/link/tls/root_ca_certificate": ca}
    )
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_session(no_cert).close()


# ------------------------------------------------------------------------------------- settings and config file


def test_security_section_expands_into_zenoh_tls_and_acl_settings(deployment):
    router_cfg = bus_config_from(load_file(deployment / "router.yaml"), env={}, base_dir=deployment)
    assert router_cfg.security is not None and Path(router_cfg.security.ca) == deployment / "certs" / "ca.pem"
    conf = router_cfg.to_zenoh()
    import json

    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["listen_certificate"].endswith("certs/router.pem")
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    client_cfg = bus_config_from(load_file(deployment / "camera.yaml"), env={}, base_dir=deployment)
    assert "access_control" not in zenoh_settings(client_cfg.security, client_cfg.mode)


def test_consumer_grants_only_subscribe_to_poses():
    acl = access_control({"consumer": ["c1", "c2"]})
    ingress = [r for r in acl["rules"] if r["flows"] == ["ingress"]]
    assert {m for r in ingress for m in r["messages"]} == {"declare_subscriber", "liveliness_token"}
    subscribe = next(r for r in ingress if "declare_subscriber" in r["messages"])
    assert subscribe["key_exprs"] == [keys.ALL_POSES]
    assert acl["subjects"] == [{"id": "consumer", "cert_common_names": ["c1", "c2"]}]
    assert set(ROLE_GRANTS) == set(ROLES)
    assert ROLE_GRANTS["camera"].publish[0] == keys.ALL_FRAMES and not ROLE_GRANTS["consumer"].publish
    assert ROLE_GRANTS["filter"].query == (f"{keys.PREFIX}/gpu/*/score",)


@pytest.mark.parametrize(
    "section, problem",
    [
        ({"ca": "ca.pem", "cert": "c.pem"}, "needs key"),
        ({"ca": "ca.pem", "cert": "c.pem", "key": "c.key", "colour": 1}, "unknown security"),
        ({"ca": "ca.pem", "cert": "c.pem", "key": "c.key", "access_control": {"admin": ["x"]}}, "unknown role"),
        ({"ca": "ca.pem", "cert": "c.pem", "key": "c.key", "access_control": {"gpu": []}}, "non-empty"),
        ({"ca": "a", "cert": "b", "key": "c", "access_control": {"gpu": ["x"], "camera": ["x"]}}, "two roles"),
    ],
)
def test_bad_security_sections_give_clear_errors(section, problem):
    with pytest.raises(SecurityConfigError, match=problem):
        security_spec_from(section)
    with pytest.raises(ConfigError, match=problem):
        bus_config_from({"security": section}, env={})


def test_insecure_endpoints_and_missing_files_are_refused(deployment, tmp_path):
    data = load_file(deployment / "camera.yaml")
    cfg = bus_config_from(data, env={}, base_dir=deployment)
    with pytest.raises(ConfigError, match="not tls"):
        cfg.with_overrides(connect=("tcp/127.0.0.1:7447",)).to_zenoh()
    with pytest.raises(ConfigError, match="not tls"):
        cfg.with_overrides(listen=("tcp/127.0.0.1:0",)).to_zenoh()
    (tmp_path / "certs").mkdir()
    shutil.copy(deployment / "certs" / "ca.pem", tmp_path / "certs" / "ca.pem")
    with pytest.raises(CertificateFileError, match="security.cert: file .*camera.pem not found"):
        bus_config_from(data, env={}, base_dir=tmp_path).to_zenoh()


# ------------------------------------------------------------------------------ one file, a certificate per role


def test_identities_give_each_role_its_own_certificate(deployment):
    data = load_file(deployment / "deploy.yaml")
    for role in ("router", "gpu", "filter", "camera", "client", "consumer", "monitor"):
        cfg = bus_config_from(data, env={}, base_dir=deployment, role=role)
        assert Path(cfg.security.cert) == deployment / "certs" / f"{role}.pem"
        assert Path(cfg.security.key) == deployment / "certs" / f"{role}.key"
    section = {"ca": "ca.pem", "cert": "any.pem", "key": "any.key",
               "identities": {"gpu": {"cert": "gpu.pem", "key": "gpu.key"}}}
    assert security_spec_from(section, role="camera").cert == "any.pem"  # no entry: the top-level identity
    assert security_spec_from(section, role="gpu").cert == "gpu.pem"
    assert security_spec_from(section).cert == "any.pem"  # a tool without a role
    del section["cert"], section["key"]
    with pytest.raises(SecurityConfigError, match="for role camera: add identities.camera"):
        security_spec_from(section, role="camera")
    with pytest.raises(SecurityConfigError, match="unknown role 'admin'"):
        security_spec_from({**section, "identities": {"admin": {"cert": "a", "key": "b"}}}, role="gpu")
    with pytest.raises(SecurityConfigError, match="exactly cert and key"):
        security_spec_from({**section, "identities": {"gpu": {"cert": "a"}}}, role="gpu")


def test_up_runs_a_secured_deployment_from_one_file(deployment, mustard_model, tmp_path):
    """``rbpose up`` with examples/secure/deploy.yaml: router, GPU worker, filter and camera each join with
    their own certificate, and poses reach a consumer. The router's ACL would silence any process holding the
    wrong role's certificate (the denials are tested above), so poses arriving show every identity right."""
    import os

    import yaml
    from busutil import first_pose, rbpose_up

    from rbpose.client import TrackerClient
    from rbpose.common.bus import session

    endpoint = f"tls/localhost:{free_port()}"
    cfg = yaml.safe_load((deployment / "deploy.yaml").read_text())
    cfg["zenoh"]["connect"] = [endpoint]
    cfg["router"]["listen"] = [endpoint]
    cfg["gpu_worker"].update(models=[str(mustard_model)], threads=1)
    cfg["cameras"][0].update(frames=30, fps=15)
    cfg["tracks"] = [{"track": "s0", "object": "006_mustard_bottle", "camera": "cam0", "bbox": [250, 150, 120, 180]}]
    path = deployment / "deploy-test.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = dict(os.environ, RBPOSE_MODELS=str(mustard_model.parent))
    consumer = bus_config_from(load_file(path), env={}, base_dir=deployment, role="consumer")
    with rbpose_up(path, env, tmp_path / "logs") as up, session(consumer) as s, TrackerClient(session=s) as client:
        assert up.wait_started(4)
        with client.poses(track="s0") as poses:
            got = first_pose(poses, up.proc, 120)
        logs = {f.name: f.read_text()[-800:] for f in (tmp_path / "logs").glob("*.log")}
        assert got is not None and got.object == "006_mustard_bottle", logs
