"""Helpers for tests that open real Zenoh sessions on loopback."""

from __future__ import annotations

import time
from collections.abc import Callable

from rbpose.common.config import BusConfig


def hub_config(endpoint: str) -> BusConfig:
    """The rendezvous peer: listens on ``endpoint``, connects nowhere, multicast off."""
    return BusConfig(mode="peer", listen=(endpoint,), connect=(), multicast=False)


def peer_config(endpoint: str) -> BusConfig:
    """A peer joining through ``endpoint`` (listens on a free loopback port for gossip links)."""
    return BusConfig(mode="peer", listen=("tcp/127.0.0.1:0",), connect=(endpoint,), multicast=False)


def client_config(endpoint: str) -> BusConfig:
    return BusConfig(mode="client", listen=(), connect=(endpoint,), multicast=False)


def wait_until(pred: Callable[[], bool], timeout: float = 10.0, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()
