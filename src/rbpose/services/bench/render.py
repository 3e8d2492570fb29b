"""Render benchmark: renders/s of a textured YCB object at 128² and 640×480, with and without MSAA.

Prints one JSON object. Each case renders the object at random rotations for ``--seconds`` seconds in
one reused renderer (the way codebooks and synthetic scenes are rendered).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--object", default="006_mustard_bottle", help="object name or BOP id")
    parser.add_argument("--seconds", type=float, default=2.0, help="time per case")
    parser.add_argument("--max-texture-px", type=int, default=2048)


def _gl_renderer_name(renderer) -> str:
    try:
        from OpenGL.GL import GL_RENDERER, glGetString

        renderer._offscreen._platform.make_current()
        name = glGetString(GL_RENDERER)
        return name.decode() if isinstance(name, bytes) else str(name)
    except Exception:  # noqa: BLE001 - informational only
        return "unknown"


def run(args: argparse.Namespace) -> int:
    from rbpose.common.geometry import pose_matrix, random_rotations
    from rbpose.scene.assets import ensure_assets
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    if args.seconds <= 0:
        raise ValueError("--seconds must be > 0")
    ensure_assets(progress=False)
    info = get_object(args.object)
    mesh = RenderMesh.from_object(info, max_texture_px=args.max_texture_px)
    rng = np.random.default_rng(0)
    rotations = random_rotations(256, rng)
    results = []
    gl_name = None
    for msaa in (False, True):
        r = Renderer(640, 480, msaa=msaa)
        gl_name = gl_name or _gl_renderer_name(r)
        for (w, h), modes in [((128, 128), ("rgb+depth", "depth", "flat")), ((640, 480), ("rgb+depth",))]:
            f = 1.3 * w  # object fills about 3/4 of a 128² crop at 1 m... scaled with the image width
            K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
            z = 1.2 * info.diameter_m * f / w * 1.0
            for mode in modes:
                kw = {"depth_only": mode == "depth", "flat": mode == "flat"}
                r.render([(mesh, pose_matrix(rotations[0], [0, 0, z]))], K, w, h, **kw)  # upload / warm-up
                n, t0 = 0, time.perf_counter()
                while time.perf_counter() - t0 < args.seconds:
                    T = pose_matrix(rotations[n % len(rotations)], [0, 0, z])
                    r.render([(mesh, T)], K, w, h, **kw)
                    n += 1
                dt = time.perf_counter() - t0
                results.append({"size": f"{w}x{h}", "msaa": msaa, "mode": mode, "renders": n,
                                "renders_per_s": round(n / dt, 1), "ms_per_render": round(1000 * dt / n, 2)})
        r.close()
    print(json.dumps({
        "bench": "render", "object": info.name, "faces": int(len(mesh.trimesh.faces)),
        "max_texture_px": args.max_texture_px, "gl_renderer": gl_name,
        "platform": os.environ.get("PYOPENGL_PLATFORM"), "cpu_count": os.cpu_count(),
        "machine": platform.machine(), "results": results,
    }, indent=1))
    return 0
