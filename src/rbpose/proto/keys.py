"""Versioned Zenoh key expressions: the whole key space of rbpose in one place.

Every key starts with ``rbpose/@v1``; a chunk starting with ``@`` is never matched by wildcards, so a future
``@v2`` deployment cannot receive ``@v1`` traffic by accident. Identifiers (camera, worker, track, role ids)
are 1–64 characters of ``[A-Za-z0-9_.-]``.

=====================================  =================  ====================  ==========================
key                                    publisher          subscriber            rate / QoS
=====================================  =================  ====================  ==========================
``cam/<camera>/frame``                 camera             GPU workers           camera rate; DROP, express,
                                                                                data priority; latest wins
``cam/<camera>/info``                  camera             filters, consumers    per frame; small notice
                                                                                (no pixels); DROP, express
``cam/<camera>/gt``                    synthetic camera   evaluation, demo      per frame; BLOCK
``gpu/<worker>/score``                 GPU worker         filters (``get``)     queryable; per track per
                                       (queryable)                              frame; interactive priority
``gpu/<worker>/status``                GPU worker         launcher, ``watch``   1 Hz
``track/<track>/cmd``                  clients            filters               on demand; BLOCK, reliable
``track/<track>/pose``                 filter             consumers             per frame; DROP, express
``alive/<role>/<id>``                  every service      anyone (liveliness)   liveliness token
``filter/<id>/tracks``                 filter             clients (``get``)     queryable: hosted tracks
=====================================  =================  ====================  ==========================
"""

from __future__ import annotations

import re

PREFIX = "rbpose/@v1"
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
ROLES = ("camera", "gpu", "filter", "consumer", "router", "launcher")


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid key chunk (1–64 chars of ``[A-Za-z0-9_.-]``), else raise ValueError."""
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"invalid {what} {value!r}: use 1-64 characters of [A-Za-z0-9_.-]")
    return value


def frame(camera: str) -> str:
    """Key of the full frames (pixels) of ``camera``."""
    return f"{PREFIX}/cam/{check_id(camera, 'camera')}/frame"


def frame_info(camera: str) -> str:
    """Key of the per-frame notices (no pixels) of ``camera``."""
    return f"{PREFIX}/cam/{check_id(camera, 'camera')}/info"


def ground_truth(camera: str) -> str:
    """Key of the ground-truth poses published by a synthetic camera."""
    return f"{PREFIX}/cam/{check_id(camera, 'camera')}/gt"


def score(worker: str) -> str:
    """Key of a GPU worker's scoring queryable."""
    return f"{PREFIX}/gpu/{check_id(worker, 'worker')}/score"


def worker_status(worker: str) -> str:
    """Key of a GPU worker's 1 Hz status."""
    return f"{PREFIX}/gpu/{check_id(worker, 'worker')}/status"


def track_command(track: str) -> str:
    """Key on which clients publish ``TrackCommand`` s for ``track``."""
    return f"{PREFIX}/track/{check_id(track, 'track')}/cmd"


def pose(track: str) -> str:
    """Key on which the filter publishes ``PoseEstimate`` s of ``track``."""
    return f"{PREFIX}/track/{check_id(track, 'track')}/pose"


def filter_tracks(filter_id: str) -> str:
    """Key of a filter worker's queryable listing the tracks it hosts."""
    return f"{PREFIX}/filter/{check_id(filter_id, 'filter')}/tracks"


def alive(role: str, ident: str) -> str:
    """Liveliness token key of service ``ident`` with ``role`` (one of ``ROLES``)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; known: {', '.join(ROLES)}")
    return f"{PREFIX}/alive/{role}/{check_id(ident, role)}"


# Wildcards used by subscribers.
ALL_FRAMES = f"{PREFIX}/cam/*/frame"
ALL_FRAME_INFOS = f"{PREFIX}/cam/*/info"
ALL_GROUND_TRUTH = f"{PREFIX}/cam/*/gt"
ALL_TRACK_COMMANDS = f"{PREFIX}/track/*/cmd"
ALL_POSES = f"{PREFIX}/track/*/pose"
ALL_WORKER_STATUS = f"{PREFIX}/gpu/*/status"
ALL_FILTER_TRACKS = f"{PREFIX}/filter/*/tracks"


def alive_all(role: str | None = None) -> str:
    """Wildcard matching the liveliness tokens of one role (or all roles)."""
    return f"{PREFIX}/alive/{role}/*" if role else f"{PREFIX}/alive/**"


def parse_alive(key: str) -> tuple[str, str]:
    """``(role, id)`` of a liveliness key; ValueError if it is not one."""
    parts = str(key).split("/")
    if len(parts) != 5 or "/".join(parts[:2]) != PREFIX or parts[2] != "alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return parts[3], parts[4]


def chunk(key: str, index: int) -> str:
    """The ``index``-th chunk after the prefix (``cam/<camera>/frame`` -> index 1 is the camera)."""
    parts = str(key).split("/")[2:]
    return parts[index]
