"""``rbpose router``: a real Zenoh router (a session opened in router mode; there is no zenohd package here).

Run one per host in multi-machine setups; local services connect to it as clients or peers, routers mesh with
``--connect`` to each other.
"""

from __future__ import annotations

import argparse
import logging

from rbpose.common.bus import StopFlag, open_session
from rbpose.common.config import BusConfig, add_bus_arguments, bus_config_from_args

log = logging.getLogger("rbpose.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cfg = bus_config_from_args(args, role="router").with_overrides(mode="router")
    default = BusConfig()
    # Without flags or file settings a router listens on the rendezvous port; listen endpoints from the config
    # file (e.g. tls/ in a secured deployment) are kept.
    if cfg.listen == default.listen:
        cfg = cfg.with_overrides(listen=("tcp/127.0.0.1:7447",))
    if not args.connect:  # routers mesh only where told to (the file's connect is for its clients)
        cfg = cfg.with_overrides(connect=())
    stop = StopFlag()
    s = open_session(cfg)
    log.info("router %s listening on %s", s.zid(), ", ".join(cfg.listen))
    print(f"rbpose router {s.zid()} listening on {', '.join(cfg.listen)}", flush=True)
    try:
        stop.wait()
    finally:
        s.close()
    return 0
