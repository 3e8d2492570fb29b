"""Real rbpose services on loopback for the client and example tests (no mocks).

:func:`live_stack` starts, in this process, a rendezvous peer (the hub), a GPU worker and a filter worker on
their own Zenoh sessions (multicast off, an explicit free port), and yields a :class:`Stack` whose ``conf``
lets a client (or an example's ``main``) join as a peer. :func:`render_clip` renders a short synthetic video
with ground truth and writes it with ``cv2.VideoWriter``; :func:`load_example` imports ``examples/<name>.py``.
Shared by ``tests/client`` and ``tests/examples`` (tests/conftest.py puts every test folder on ``sys.path``).
"""

from __future__ import annotations

import importlib.util
import os
import socket
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from busutil import hub_config, peer_config

from rbpose.common.bus import LivelinessWatcher, session
from rbpose.common.config import BusConfig

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load_example(name: str):
    """Import ``examples/<name>.py`` as a module (its ``__main__`` block does not run)."""
    path = REPO / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"rbpose_example_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # pycdr2 and dataclasses look the module of a class up here
    spec.loader.exec_module(module)
    return module


@dataclass
class Clip:
    """A rendered clip: ``path`` (video file), ``frames`` (N, H, W, 3) uint8 RGB as rendered (before the video
    codec), ``K`` (3, 3), ``fps``, per object ``T0`` (4, 4) pose and ``box0`` (x, y, w, h) px in frame 0."""

    path: Path
    frames: np.ndarray
    K: np.ndarray
    fps: float
    objects: list[str]
    T0: dict[str, np.ndarray]
    box0: dict[str, tuple[float, float, float, float]]


def render_clip(
    out: Path, objects: Sequence[str], n_frames: int = 40, fps: float = 15.0, seed: int = 5
) -> Clip:
    """Render ``n_frames`` 640x480 frames of ``objects`` (rbpose.scene.synth) and write them to ``out``
    (``mp4v``; Motion-JPEG ``.avi`` where this OpenCV cannot write mp4v)."""
    from rbpose.scene.synth import SynthConfig, SyntheticScene

    cfg = SynthConfig(fps=fps, jpeg_quality=None, motion_blur=0.0, z_range=(0.6, 0.9), background="noise",
                      max_texture_px=512)
    scene = SyntheticScene(list(objects), n_frames, seed=seed, config=cfg)
    try:
        frames = [scene.frame(i) for i in range(n_frames)]
    finally:
        scene.close()
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (cfg.width, cfg.height))
    if not writer.isOpened():
        out = out.with_suffix(".avi")
        writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"MJPG"), fps, (cfg.width, cfg.height))
    assert writer.isOpened(), f"cv2.VideoWriter cannot write {out}"
    for f in frames:
        writer.write(np.ascontiguousarray(f.rgb[:, :, ::-1]))
    writer.release()
    first = frames[0]
    return Clip(
        path=out,
        frames=np.stack([f.rgb for f in frames]),
        K=first.K.copy(),
        fps=fps,
        objects=list(objects),
        T0={gt.name: gt.T_cam_obj.copy() for gt in first.objects},
        box0={gt.name: tuple(float(v) for v in gt.bbox_obj) for gt in first.objects},
    )


@dataclass
class Stack:
    """Running services: ``endpoint`` of the hub, ``conf`` for a joining peer, the hub's ``session``, the
    ``gpu`` and ``filter`` service objects (their counters and tracks can be inspected)."""

    endpoint: str
    conf: BusConfig
    session: object
    gpu: object | None
    filter: object | None
    scorer: object | None
    threads: list[threading.Thread] = field(default_factory=list)


@contextmanager
def models_env(model_folders: Sequence[Path], root: Path) -> Iterator[Path]:
    """A models folder ``root`` holding links to ``model_folders``, set as ``RBPOSE_MODELS`` meanwhile (the
    filter worker looks codebooks up by object name there)."""
    root.mkdir(parents=True, exist_ok=True)
    for folder in model_folders:
        link = root / Path(folder).name
        if not link.exists():
            link.symlink_to(Path(folder).resolve(), target_is_directory=True)
    old = os.environ.get("RBPOSE_MODELS")
    os.environ["RBPOSE_MODELS"] = str(root)
    try:
        yield root
    finally:
        if old is None:
            os.environ.pop("RBPOSE_MODELS", None)
        else:
            os.environ["RBPOSE_MODELS"] = old


@contextmanager
def live_stack(
    model_folders: Sequence[Path] = (),
    *,
    gpu: bool = True,
    filter: bool = True,
    scorer=None,
    worker_id: str = "gpu0",
    filter_id: str = "filter0",
    budget_fraction: float | None = None,
) -> Iterator[Stack]:
    """Hub + (optionally) a GPU worker serving ``model_folders`` (or the given ``scorer``) + a filter worker,
    all on a fresh loopback endpoint. Services are stopped and sessions closed on exit. The filter's compute
    budget is off unless ``budget_fraction`` is given: what the tests check (a replay equal to its recording,
    a client's poses) must not depend on the machine's speed; the budget has its own tests."""
    import torch

    from rbpose.filter_worker.service import FilterOptions, FilterWorker
    from rbpose.gpu_worker.batcher import BatchPolicy
    from rbpose.gpu_worker.scorer import Scorer
    from rbpose.gpu_worker.service import GpuWorker, WorkerOptions

    torch.set_num_threads(1)
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    with ExitStack() as es:
        hub = es.enter_context(session(hub_config(ep)))
        stack = Stack(ep, peer_config(ep), hub, None, None, None)
        if gpu:
            stack.scorer = scorer or Scorer.from_model_folders(list(model_folders), device="cpu")
            g = es.enter_context(session(peer_config(ep)))
            stack.gpu = GpuWorker(g, stack.scorer, WorkerOptions(worker_id, policy=BatchPolicy(max_wait_ms=4)))
            stack.threads.append(threading.Thread(target=stack.gpu.run, args=(stop,), daemon=True))
        if filter:
            f = es.enter_context(session(peer_config(ep)))
            stack.filter = FilterWorker(f, FilterOptions(filter_id, reply_timeout_ms=400, seed=0,
                                                         budget_fraction=budget_fraction))
            stack.threads.append(threading.Thread(target=stack.filter.run, args=(stop,), daemon=True))
        for t in stack.threads:
            t.start()
        watchers = [LivelinessWatcher(hub, role) for role, on in (("gpu", gpu), ("filter", filter)) if on]
        for w in watchers:
            assert w.wait_for(1, 20), "a service did not come up"
            w.close()
        try:
            yield stack
        finally:
            stop.set()
            for t in stack.threads:
                t.join(10)
