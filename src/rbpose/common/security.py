"""Transport security for the bus: TLS with mutual authentication, and the router's access control.

Every process of a secured deployment holds a certificate signed by the deployment's private certificate
authority (CA). Services and clients are Zenoh *clients* of a router over ``tls/`` endpoints; the router
refuses any link whose certificate was not signed by the CA (mutual TLS), and its access-control list (ACL)
gives each certificate common name (CN) only the traffic its role needs, everything else denied:

=========  ==================================================================================================
role       may
=========  ==================================================================================================
camera     publish ``cam/*/frame|info|gt``; subscribe to poses (lockstep mode); watch liveliness
gpu        subscribe to frames; serve ``gpu/*/score``; publish ``gpu/*/status``
filter     subscribe to frame notices and track commands; query ``gpu/*/score``; publish poses;
           serve ``filter/*/tracks``; watch GPU and filter liveliness
client     publish track commands; query ``filter/*/tracks``; subscribe to poses; watch liveliness
consumer   subscribe to poses, nothing else
monitor    subscribe to everything that is published (frames, notices, ground truth, poses, status); watch
           liveliness (``rbpose view`` / ``watch``); never publishes or queries
=========  ==================================================================================================

and each role may declare liveliness tokens under its own ``alive/<role>/*`` only (clients, consumers and
monitors under ``alive/consumer/*``). Only ``rbpose/@v1`` keys are granted, so other key spaces are closed.

One more role is for links between routers (one router per host, meshed): ``router`` (the common name of the
router certificate) may send and receive every message kind on every ``rbpose/@v1`` key, both ways. Each
router checks its own clients against their roles; what another router forwards was checked there.

The ACL lives on the router: a message a role may not send is dropped when it enters the router
(``ingress``), and a message a role may not receive is dropped when it would leave the router towards that
role (``egress``). Zenoh filters each declaration, put, query and reply by the key expression it names; a
rule applies when its key expression *includes* the message's (``cam/*/frame`` does not grant ``cam/**``).

Everything here is pure: :func:`zenoh_settings` turns a :class:`SecuritySpec` into the zenoh settings (config
path -> JSON value) that :class:`rbpose.common.config.BusConfig` inserts into its ``zenoh.Config``. In a config
file (``common/config.py``) the spec is the ``security`` section::

    security:
      ca: certs/ca.pem            # the CA certificate (PEM) that signed every certificate of the deployment
      cert: certs/camera.pem      # this process's certificate (PEM) ...
      key: certs/camera.key       # ... and its private key (PEM, unencrypted)
      access_control:             # router only: role -> certificate common names (omit: mTLS only)
        camera: [camera]
        gpu: [gpu]
        filter: [filter]
        client: [client]
        consumer: [consumer]

Relative paths are resolved against the config file's folder.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rbpose.proto import keys

SECURE_PROTOCOLS = ("tls", "quic")


class SecurityConfigError(ValueError):
    """A security setting is invalid (unknown role, bad common name, insecure endpoint, ...)."""


class CertificateFileError(SecurityConfigError, FileNotFoundError):
    """A certificate or key file named by the security settings does not exist."""


@dataclass(frozen=True)
class Grants:
    """What one role may do on the bus, as key expressions per kind of traffic.

    ``publish``: put/delete; ``subscribe``: receive puts; ``query``: send ``get`` and receive replies;
    ``serve``: declare a queryable, receive queries and reply; ``token``: declare liveliness tokens;
    ``watch``: liveliness subscribers and liveliness queries (see who is alive).
    """

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()


_ALL_SCORES = f"{keys.PREFIX}/gpu/*/score"
_ALIVE_ALL = keys.alive_all()

ROLE_GRANTS: dict[str, Grants] = {
    "camera": Grants(
        publish=(keys.ALL_FRAMES, keys.ALL_FRAME_INFOS, keys.ALL_GROUND_TRUTH),
        subscribe=(keys.ALL_POSES,),
        token=(keys.alive_all("camera"),),
        watch=(_ALIVE_ALL,),
    ),
    "gpu": Grants(
        subscribe=(keys.ALL_FRAMES,),
        serve=(_ALL_SCORES,),
        publish=(keys.ALL_WORKER_STATUS,),
        token=(keys.alive_all("gpu"),),
    ),
    "filter": Grants(
        subscribe=(keys.ALL_FRAME_INFOS, keys.ALL_TRACK_COMMANDS),
        query=(_ALL_SCORES,),
        publish=(keys.ALL_POSES,),
        serve=(keys.ALL_FILTER_TRACKS,),
        token=(keys.alive_all("filter"),),
        watch=(keys.alive_all("gpu"), keys.alive_all("filter")),
    ),
    "client": Grants(
        publish=(keys.ALL_TRACK_COMMANDS,),
        query=(keys.ALL_FILTER_TRACKS,),
        subscribe=(keys.ALL_POSES,),
        token=(keys.alive_all("consumer"),),
        watch=(_ALIVE_ALL,),
    ),
    "consumer": Grants(subscribe=(keys.ALL_POSES,), token=(keys.alive_all("consumer"),)),
    "monitor": Grants(
        subscribe=(
            keys.ALL_FRAMES,
            keys.ALL_FRAME_INFOS,
            keys.ALL_GROUND_TRUTH,
            keys.ALL_POSES,
            keys.ALL_WORKER_STATUS,
        ),
        token=(keys.alive_all("consumer"),),
        watch=(_ALIVE_ALL,),
    ),
}

PEER_ROUTER = "router"  # access_control role of meshed routers (see the module docstring)
_ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)

# How each kind of grant becomes zenoh ACL rules: (flow, messages) pairs, seen from the router. A publisher
# also needs to *receive* subscriber declarations: a client session sends a put only when it knows of a
# matching subscriber (and ``matching_status`` reads them); without that egress rule nothing is sent (measured,
# zenoh 1.10.2). A querier needs no queryable declarations: the router routes its queries.
_GRANT_RULES: dict[str, tuple[tuple[str, tuple[str, ...]], ...]] = {
    "publish": (("ingress", ("put", "delete")), ("egress", ("declare_subscriber",))),
    "subscribe": (("ingress", ("declare_subscriber",)), ("egress", ("put", "delete"))),
    "query": (("ingress", ("query",)), ("egress", ("reply",))),
    "serve": (("ingress", ("declare_queryable", "reply")), ("egress", ("query",))),
    "token": (("ingress", ("liveliness_token",)),),
    "watch": (
        ("ingress", ("declare_liveliness_subscriber", "liveliness_query")),
        ("egress", ("liveliness_token",)),
    ),
}


def _check_common_name(cn: Any, role: str) -> str:
    if not isinstance(cn, str) or not cn or len(cn) > 64 or any(c in cn for c in "\n\r\t"):
        raise SecurityConfigError(f"access_control.{role}: bad certificate common name {cn!r}")
    return cn


def _roles(value: Any) -> dict[str, tuple[str, ...]]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise SecurityConfigError("security.access_control must map roles to lists of certificate common names")
    roles: dict[str, tuple[str, ...]] = {}
    seen: dict[str, str] = {}
    for role, names in value.items():
        if role not in ROLE_GRANTS and role != PEER_ROUTER:
            known = ", ".join((*ROLE_GRANTS, PEER_ROUTER))
            raise SecurityConfigError(f"security.access_control: unknown role {role!r}; known: {known}")
        if isinstance(names, str):
            names = [names]
        if not isinstance(names, Sequence) or not names:
            raise SecurityConfigError(f"security.access_control.{role} must be a non-empty list of common names")
        roles[role] = tuple(_check_common_name(cn, role) for cn in names)
        for cn in roles[role]:
            if cn in seen and seen[cn] != role:
                raise SecurityConfigError(f"certificate common name {cn!r} is given two roles: {seen[cn]}, {role}")
            seen[cn] = role
    return roles


@dataclass(frozen=True)
class SecuritySpec:
    """One process's TLS identity, and (on the router) who may do what.

    ``ca``, ``cert``, ``key``: paths of PEM files (the deployment's CA certificate; this process's certificate
    and unencrypted private key). ``roles``: role -> certificate common names; used only by a router, where it
    becomes the access-control list; empty means mutual TLS only (any certificate of the CA may do anything).
    ``verify_name_on_connect``: check that the router's certificate names the host in the ``tls/`` endpoint.
    """

    ca: str
    cert: str
    key: str
    roles: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    verify_name_on_connect: bool = True

    def __post_init__(self) -> None:
        for what in ("ca", "cert", "key"):
            if not isinstance(getattr(self, what), str) or not getattr(self, what):
                raise SecurityConfigError(f"security.{what} must be a file path")
        object.__setattr__(self, "roles", _roles(self.roles))

    def check_files(self) -> None:
        """Raise :class:`CertificateFileError` naming the first of ``ca``/``cert``/``key`` that is missing."""
        for what in ("ca", "cert", "key"):
            path = Path(getattr(self, what))
            if not path.is_file():
                raise CertificateFileError(f"security.{what}: file {path} not found")


IDENTITY_NAMES = ("router", *ROLE_GRANTS)  # who may have an entry in a security section's ``identities``


def security_spec_from(
    section: Mapping[str, Any], base_dir: str | Path | None = None, role: str | None = None
) -> SecuritySpec:
    """A :class:`SecuritySpec` from a config file's ``security`` section; relative paths join ``base_dir``.

    ``role``: who is asking (``router``, ``camera``, ``gpu``, ``filter``, ``client``, ``consumer``,
    ``monitor``; None for tools without one). One deployment file can give every role its own certificate
    under ``identities: {gpu: {cert: ..., key: ...}, ...}`` (what ``rbpose up`` uses); a role without an entry
    falls back to the top-level ``cert`` / ``key``.
    """
    if not isinstance(section, Mapping):
        raise SecurityConfigError("'security' section must be a mapping")
    unknown = set(section) - {"ca", "cert", "key", "identities", "access_control", "verify_name_on_connect"}
    if unknown:
        raise SecurityConfigError(f"unknown security settings: {sorted(unknown)}")
    identities = section.get("identities") or {}
    if not isinstance(identities, Mapping):
        raise SecurityConfigError("security.identities must map a role to {cert, key}")
    for name, ident in identities.items():
        if name not in IDENTITY_NAMES:
            raise SecurityConfigError(
                f"security.identities: unknown role {name!r}; use one of {', '.join(IDENTITY_NAMES)}"
            )
        if not isinstance(ident, Mapping) or set(ident) != {"cert", "key"}:
            raise SecurityConfigError(f"security.identities.{name} must have exactly cert and key")
    if role is not None and role not in IDENTITY_NAMES:
        raise SecurityConfigError(f"unknown role {role!r}; use one of {', '.join(IDENTITY_NAMES)}")
    chosen = identities.get(role) if role is not None else None
    prefix = f"identities.{role}." if chosen is not None else ""
    ident = dict(chosen) if chosen is not None else {k: section.get(k) for k in ("cert", "key")}
    missing = [k for k in ("ca",) if not section.get(k)] + [k for k in ("cert", "key") if not ident.get(k)]
    if missing:
        who = f" (for role {role}: add identities.{role} or a top-level cert and key)" if role else ""
        raise SecurityConfigError(f"security section needs {', '.join(missing)} (PEM file paths){who}")
    base = Path(base_dir) if base_dir is not None else None

    def path(value: Any, what: str) -> str:
        if not isinstance(value, str | Path):
            raise SecurityConfigError(f"security.{what} must be a file path, got {value!r}")
        p = Path(value).expanduser()
        return str(base / p if base is not None and not p.is_absolute() else p)

    verify = section.get("verify_name_on_connect", True)
    if not isinstance(verify, bool):
        raise SecurityConfigError("security.verify_name_on_connect must be true or false")
    return SecuritySpec(
        ca=path(section["ca"], "ca"),
        cert=path(ident["cert"], prefix + "cert"),
        key=path(ident["key"], prefix + "key"),
        roles=section.get("access_control") or {},
        verify_name_on_connect=verify,
    )


def tls_settings(spec: SecuritySpec) -> dict[str, Any]:
    """``transport/link/tls`` for mutual TLS: the same identity for listening and connecting.

    ``enable_mtls`` must be set on both sides: a connecting session sends its certificate only when it is on,
    and a listening one then requires a certificate signed by ``root_ca_certificate``.
    """
    return {
        "root_ca_certificate": spec.ca,
        "listen_certificate": spec.cert,
        "listen_private_key": spec.key,
        "connect_certificate": spec.cert,
        "connect_private_key": spec.key,
        "enable_mtls": True,
        "verify_name_on_connect": spec.verify_name_on_connect,
    }


def access_control(roles: Mapping[str, Sequence[str]]) -> dict[str, Any]:
    """The zenoh ``access_control`` section: deny by default, each role's :data:`ROLE_GRANTS` allowed.

    ``roles``: role -> certificate common names (``router``: the routers of other hosts). Returns one subject
    and one policy per role and one rule per (role, grant kind, flow); rule ids look like
    ``camera-publish-ingress`` (meshed routers: one rule, ``router-all``).
    """
    roles = _roles(roles)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, names in roles.items():
        rule_ids: list[str] = []
        subjects.append({"id": role, "cert_common_names": list(names)})
        if role == PEER_ROUTER:  # a meshed router: everything in the key space, both ways
            rules.append(
                {
                    "id": "router-all",
                    "permission": "allow",
                    "flows": ["ingress", "egress"],
                    "messages": list(_ALL_MESSAGES),
                    "key_exprs": [f"{keys.PREFIX}/**"],
                }
            )
            policies.append({"id": role, "rules": ["router-all"], "subjects": [role]})
            continue
        grants = ROLE_GRANTS[role]
        for kind, flows in _GRANT_RULES.items():
            key_exprs = list(getattr(grants, kind))
            if not key_exprs:
                continue
            for flow, messages in flows:
                rule_id = f"{role}-{kind}-{flow}"
                rules.append(
                    {
                        "id": rule_id,
                        "permission": "allow",
                        "flows": [flow],
                        "messages": list(messages),
                        "key_exprs": key_exprs,
                    }
                )
                rule_ids.append(rule_id)
        policies.append({"id": role, "rules": rule_ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def insecure_endpoints(endpoints: Iterable[str]) -> list[str]:
    """The endpoints that are not TLS or QUIC (they would bypass authentication)."""
    return [ep for ep in endpoints if ep.split("/", 1)[0] not in SECURE_PROTOCOLS]


def zenoh_settings(spec: SecuritySpec, mode: str) -> dict[str, Any]:
    """Zenoh config path -> JSON value for ``spec`` in ``mode`` (``peer``, ``client`` or ``router``).

    Always mutual TLS; a router with ``spec.roles`` also gets the access-control list. Clients and peers never
    get an ACL: it is enforced where the traffic meets, on the router.
    """
    if mode not in ("peer", "client", "router"):
        raise SecurityConfigError(f"zenoh mode {mode!r} unknown")
    settings: dict[str, Any] = {"transport/link/tls": tls_settings(spec)}
    if mode == "router" and spec.roles:
        settings["access_control"] = access_control(spec.roles)
    return settings
