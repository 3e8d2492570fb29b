"""``rbpose up --config FILE``: start a deployment from one config file and keep it running.

Sections of the file (all optional except what you use; see ``examples/deploy.yaml``)::

    zenoh: {mode: client, connect: [tcp/127.0.0.1:7447]}   # how every service joins the bus
    router: {listen: [tcp/0.0.0.0:7447]}                   # run a router here first
    # ... and mesh it with another host's router: router: {listen: [...], connect: [tcp/HOST_A:7447]}
    # (one router per host; see examples/two_hosts/)
    gpu_worker: {id: gpu0, models: [006_mustard_bottle], device: cuda, max_batch_rois: 800}
    filter: {workers: 2, params: {n_particles: 100}, objects: {005_tomato_soup_can: {...}}}
    cameras: [{id: cam0, source: video, path: clip.mp4, fps: 30, loop: true}]   # depth: true sends depth
    tracks: [{track: t1, object: 006_mustard_bottle, camera: cam0, bbox: [200, 120, 90, 160]}]
    security: {ca: ..., identities: {router: {cert, key}, gpu: ..., filter: ..., camera: ..., client: ...},
               access_control: {...}}                  # optional: mutual TLS, one certificate per role

Every process gets the same file (``RBPOSE_CONFIG``) and takes its own certificate from
``security.identities`` by its role (router, gpu, filter, camera; the track starter is a client), so a
secured deployment starts with one command (``examples/secure/deploy.yaml``, ``docs/security.md``).

Ctrl-C (or SIGTERM) stops every process it started.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import bus_config_from, load_file

from .launcher import ProcessGroup


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="deployment file (YAML/JSON)")
    parser.add_argument("--logs", help="folder for the services' logs")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")


def plan(config: dict, config_path: str) -> list[tuple[str, list[str]]]:
    """The processes a deployment file asks for, as (name, rbpose arguments), in start order."""
    base = ["--config", config_path]
    procs: list[tuple[str, list[str]]] = []
    if "router" in config:
        r = config["router"] or {}
        listen = sum((["--listen", e] for e in r.get("listen", ["tcp/127.0.0.1:7447"])), [])
        connect = sum((["--connect", e] for e in r.get("connect", [])), [])
        procs.append(("router", ["router", *listen, *connect]))
    if "gpu_worker" in config:
        g = config["gpu_worker"] or {}
        procs.append(("gpu", ["gpu-worker", *base, "--id", str(g.get("id", "gpu0"))]))
    if "filter" in config:
        f = config["filter"] or {}
        n = int(f.get("workers", 1))
        if n < 1:
            raise ValueError("filter.workers must be >= 1")
        for i in range(n):
            procs.append((f"filter{i}", ["filter-worker", *base, "--id", f"{f.get('id', 'filter')}{i}"]))
    for i, cam in enumerate(config.get("cameras") or []):
        if not isinstance(cam, dict) or "source" not in cam:
            raise ValueError(f"cameras[{i}] needs at least a 'source'")
        args = ["camera", *base, "--camera", str(cam.get("id", f"cam{i}")), "--source", cam["source"]]
        for key in ("path", "fps", "objects", "frames", "seed", "jpeg", "K", "serial"):
            if key in cam:
                args += [f"--{key}", str(cam[key])]
        if cam.get("loop"):
            args.append("--loop")
        if cam.get("depth"):  # depth: true, or the name of a sensor model ("stereo") to add to the source's
            args.append("--depth")
            if isinstance(cam["depth"], str):
                args += ["--depth-noise", cam["depth"]]
        procs.append((f"camera-{cam.get('id', i)}", args))
    return procs


def run(args: argparse.Namespace) -> int:
    from rbpose.client import TrackerClient

    path = str(Path(args.config).resolve())
    config = load_file(path)
    procs = plan(config, path)
    if not procs:
        raise ValueError(f"{path} asks for no service (router, gpu_worker, filter, cameras)")
    stop = StopFlag()
    env = dict(os.environ, RBPOSE_CONFIG=path, PYTHONUNBUFFERED="1")
    end = time.monotonic() + args.duration if args.duration else None
    with ProcessGroup(env, args.logs) as group:
        for name, argv in procs:
            group.start(name, argv)
            if name == "router":
                time.sleep(0.5)
        tracks = config.get("tracks") or []
        if tracks:
            starter = bus_config_from(config, base_dir=Path(path).parent, role="client")
            with session(starter) as s, TrackerClient(session=s) as client:
                client.wait_ready(timeout=120)
                for t in tracks:
                    client.start(t["track"], t["object"], t["camera"], bbox=t.get("bbox"), pose=None)
                time.sleep(0.3)
        print(f"rbpose up: {len(procs)} processes running; Ctrl-C stops them", flush=True)
        while not stop.is_set() and (end is None or time.monotonic() < end):
            dead = group.failed()
            if dead:
                print(f"rbpose up: {', '.join(dead)} exited with an error; stopping", flush=True)
                return 1
            stop.wait(0.5)
    return 0
