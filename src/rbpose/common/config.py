"""The one configuration loader: Zenoh connection settings from a file, the environment and flags.

Precedence (later wins): built-in defaults < config file (YAML or JSON; ``--config`` or ``RBPOSE_CONFIG``)
< environment (``RBPOSE_ZENOH_MODE``, ``RBPOSE_ZENOH_CONNECT``, ``RBPOSE_ZENOH_LISTEN`` (comma-separated
endpoints), ``RBPOSE_ZENOH_MULTICAST`` (0/1), ``RBPOSE_ZENOH_SHM`` (0/1), ``RBPOSE_ZENOH_JSON5`` (raw extra
zenoh settings)) < command-line flags.

The embedded default is peer-to-peer on loopback: mode ``peer``, connect to ``tcp/127.0.0.1:7447``, listen on
a free loopback port, multicast scouting off (containers and CI break it). A process started with
``--listen tcp/127.0.0.1:7447`` (the launcher does this) is the rendezvous point; gossip scouting then lets
the peers link to each other directly.

Config file layout (all keys optional)::

    zenoh:
      mode: peer            # peer | client | router
      connect: [tcp/127.0.0.1:7447]
      listen: [tcp/127.0.0.1:0]
      multicast: false
      shared_memory: true
      max_message_size: 67108864   # bytes; the largest legal frame is 64 MiB
      extra: {}             # any zenoh config path -> JSON value, e.g. {"transport/link/tls": {...}}
    security:               # optional: mutual TLS (+ the router's access control), see common/security.py
      ca: certs/ca.pem      # paths relative to this file's folder
      cert: certs/camera.pem
      key: certs/camera.key
      identities:           # optional: a certificate per role (one deployment file for all; rbpose up)
        gpu: {cert: certs/gpu.pem, key: certs/gpu.key}
      access_control: {camera: [camera], gpu: [gpu], filter: [filter], client: [client], consumer: [consumer]}

With a ``security`` section every connect and listen endpoint must be ``tls/`` (or ``quic/``); the TLS and ACL
settings go in before ``extra``, so ``extra`` can still override any of them.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rbpose.common.security import SecuritySpec

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")


class ConfigError(ValueError):
    """A configuration file, variable or flag is invalid."""


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the Zenoh bus."""

    mode: str = "peer"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    multicast: bool = False
    shared_memory: bool = True
    max_message_size: int = 64 << 20
    extra: dict[str, Any] = field(default_factory=dict)
    security: SecuritySpec | None = None  # mutual TLS identity (+ ACL on a router); None: plain links

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"zenoh mode {self.mode!r} unknown; use one of {', '.join(MODES)}")
        for ep in (*self.connect, *self.listen):
            if not isinstance(ep, str) or "/" not in ep:
                raise ConfigError(f"bad zenoh endpoint {ep!r}; expected e.g. tcp/127.0.0.1:7447")
        if not (1024 <= int(self.max_message_size) <= 1 << 30):
            raise ConfigError("max_message_size must be between 1 KiB and 1 GiB")

    def with_overrides(self, **kw: Any) -> BusConfig:
        """A copy with some fields replaced (``None`` values are ignored)."""
        return replace(self, **{k: v for k, v in kw.items() if v is not None})

    def to_zenoh(self):
        """A ``zenoh.Config`` for these settings."""
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast)))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(self.shared_memory)))
        conf.insert_json5("transport/link/rx/max_message_size", json.dumps(int(self.max_message_size)))
        if self.mode in ("peer", "client"):
            # Keep retrying the rendezvous endpoint / router instead of failing when it is not up yet (services
            # may start before their router); callers that need peers wait for them (liveliness, wait_ready).
            conf.insert_json5("connect/exit_on_failure", json.dumps({"peer": False, "client": False}))
            conf.insert_json5("connect/timeout_ms", json.dumps({"peer": -1, "client": -1}))
        if self.security is not None:
            from rbpose.common.security import insecure_endpoints, zenoh_settings

            plain = insecure_endpoints((*self.connect, *self.listen))
            if plain:
                raise ConfigError(
                    f"security is configured but endpoints {plain} are not tls/ (or quic/): they would bypass "
                    "authentication; use tls/HOST:PORT (clients: zenoh.listen: [])"
                )
            self.security.check_files()
            for path, value in zenoh_settings(self.security, self.mode).items():
                conf.insert_json5(path, json.dumps(value))
        for path, value in self.extra.items():
            conf.insert_json5(path, json.dumps(value))
        return conf


def default_service_id(role: str) -> str:
    """``<role>-<host>-<pid>``: a unique, valid key chunk for a service that was given no id."""
    import socket

    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())[:40] or "host"
    return f"{role}-{host}-{os.getpid()}"


def _endpoints(value: Any, what: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{what} must be a list of endpoints")
    return tuple(value)


def _bool(value: Any, what: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
        return True
    if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"{what} must be a boolean, got {value!r}")


def load_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read a YAML or JSON config file into a dict (ConfigError if missing or malformed)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} not found")
    text = p.read_text()
    try:
        if p.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text) or {}
    except Exception as exc:
        raise ConfigError(f"config file {p} is not valid YAML/JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping at the top level")
    return data


def bus_config_from(
    file_data: dict[str, Any] | None = None,
    env: dict[str, str] | None = None,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    multicast: bool | None = None,
    shared_memory: bool | None = None,
    base_dir: str | os.PathLike | None = None,
    role: str | None = None,
) -> BusConfig:
    """Merge defaults, file, environment and explicit values (in that order) into a BusConfig.

    ``base_dir``: folder that relative paths of the file's ``security`` section are resolved against (the
    config file's folder; default the working directory). ``role``: the process's security role, which picks
    its certificate from ``security.identities`` (see :func:`rbpose.common.security.security_spec_from`).
    """
    env = dict(os.environ) if env is None else env
    cfg = BusConfig()
    z = (file_data or {}).get("zenoh", {}) or {}
    if not isinstance(z, dict):
        raise ConfigError("'zenoh' section must be a mapping")
    unknown = set(z) - {"mode", "connect", "listen", "multicast", "shared_memory", "max_message_size", "extra"}
    if unknown:
        raise ConfigError(f"unknown zenoh settings: {sorted(unknown)}")
    cfg = cfg.with_overrides(
        mode=z.get("mode"),
        connect=_endpoints(z["connect"], "zenoh.connect") if "connect" in z else None,
        listen=_endpoints(z["listen"], "zenoh.listen") if "listen" in z else None,
        multicast=_bool(z["multicast"], "zenoh.multicast") if "multicast" in z else None,
        shared_memory=_bool(z["shared_memory"], "zenoh.shared_memory") if "shared_memory" in z else None,
        max_message_size=z.get("max_message_size"),
        extra=z.get("extra"),
    )
    if (file_data or {}).get("security") is not None:
        from rbpose.common.security import SecurityConfigError, security_spec_from

        try:
            cfg = replace(cfg, security=security_spec_from(file_data["security"], base_dir, role))
        except SecurityConfigError as exc:
            raise ConfigError(str(exc)) from None
    if "RBPOSE_ZENOH_JSON5" in env:
        try:
            extra = json.loads(env["RBPOSE_ZENOH_JSON5"])
        except json.JSONDecodeError as exc:
            raise ConfigError(f"RBPOSE_ZENOH_JSON5 is not JSON: {exc}") from None
        cfg = cfg.with_overrides(extra={**cfg.extra, **extra})
    cfg = cfg.with_overrides(
        mode=env.get("RBPOSE_ZENOH_MODE"),
        connect=_endpoints(env["RBPOSE_ZENOH_CONNECT"], "RBPOSE_ZENOH_CONNECT")
        if "RBPOSE_ZENOH_CONNECT" in env
        else None,
        listen=_endpoints(env["RBPOSE_ZENOH_LISTEN"], "RBPOSE_ZENOH_LISTEN") if "RBPOSE_ZENOH_LISTEN" in env else None,
        multicast=_bool(env["RBPOSE_ZENOH_MULTICAST"], "RBPOSE_ZENOH_MULTICAST")
        if "RBPOSE_ZENOH_MULTICAST" in env
        else None,
        shared_memory=_bool(env["RBPOSE_ZENOH_SHM"], "RBPOSE_ZENOH_SHM") if "RBPOSE_ZENOH_SHM" in env else None,
    )
    return cfg.with_overrides(
        mode=mode,
        connect=tuple(connect) if connect is not None else None,
        listen=tuple(listen) if listen is not None else None,
        multicast=multicast,
        shared_memory=shared_memory,
    )


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The connection flags every service and client command accepts."""
    g = parser.add_argument_group("zenoh connection")
    g.add_argument("--config", help="YAML/JSON config file (default: $RBPOSE_CONFIG)")
    g.add_argument("--mode", choices=MODES, help="zenoh mode (default peer)")
    g.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help=f"endpoint to connect to (default {DEFAULT_ENDPOINT})"
    )
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on")
    g.add_argument("--multicast", action=argparse.BooleanOptionalAction, default=None, help="multicast scouting")
    g.add_argument(
        "--shm",
        dest="shared_memory",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="zenoh shared memory between local processes",
    )


def bus_config_from_args(args: argparse.Namespace, role: str | None = None) -> BusConfig:
    """BusConfig from parsed flags (see :func:`add_bus_arguments`), the environment and the config file;
    ``role`` picks the process's certificate from the file's ``security.identities``."""
    path = getattr(args, "config", None) or os.environ.get("RBPOSE_CONFIG")
    data = load_file(path) if path else None
    return bus_config_from(
        data,
        mode=getattr(args, "mode", None),
        connect=getattr(args, "connect", None),
        listen=getattr(args, "listen", None),
        multicast=getattr(args, "multicast", None),
        shared_memory=getattr(args, "shared_memory", None),
        base_dir=Path(path).resolve().parent if path else None,
        role=role,
    )


def file_section(args: argparse.Namespace, name: str) -> dict[str, Any]:
    """A named section of the config file given by ``--config`` / ``RBPOSE_CONFIG`` (empty if none)."""
    path = getattr(args, "config", None) or os.environ.get("RBPOSE_CONFIG")
    if not path:
        return {}
    section = load_file(path).get(name, {}) or {}
    if not isinstance(section, dict):
        raise ConfigError(f"section {name!r} of {path} must be a mapping")
    return section
