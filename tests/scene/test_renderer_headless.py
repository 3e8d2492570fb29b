"""The renderer works where X11 cannot be loaded (a headless GPU machine): ``import pyrender`` through
``rbpose.scene.renderer`` must not reach pyglet's windowing (libGL → libGLX → libX11), and EGL renders.

The check runs in a child process whose LD_LIBRARY_PATH puts an invalid ``libX11.so.6`` first, so every dlopen of
X11 fails there (asserted in the child, so the test cannot pass vacuously)."""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
import sys
import textwrap

import pytest

CHILD = textwrap.dedent(
    """
    import ctypes, json, sys
    try:
        ctypes.CDLL("libX11.so.6")
        x11_error = None
    except OSError as e:
        x11_error = str(e)
    import numpy as np
    import trimesh
    from rbpose.scene.renderer import Renderer, RenderMesh

    r = Renderer(160, 120)
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 0.5
    out = r.render([(RenderMesh.from_trimesh(trimesh.creation.box((0.1, 0.1, 0.1)), "box"), T)], K)
    r.close()
    import pyrender
    try:
        pyrender.Viewer(None)
        viewer = "opened"
    except RuntimeError as e:
        viewer = str(e)
    maps = open("/proc/self/maps").read()
    print(json.dumps({
        "x11_error": x11_error, "mask_px": int(out.mask.sum()), "rgb_max": int(out.rgb.max()),
        "depth_max": float(out.depth.max()), "pyglet_modules": sorted(m for m in sys.modules if m.startswith("pyglet")),
        "libX11_mapped": "libX11.so" in maps, "viewer": viewer,
    }))
    """
)

# The same import without rbpose: pyrender's own __init__ imports its viewer, hence pyglet.window.
CONTROL = "import pyrender"


def _env_without_x11(tmp_path) -> dict[str, str]:
    fake = tmp_path / "no-x11"
    fake.mkdir()
    (fake / "libX11.so.6").write_bytes(b"not a shared library\n")  # dlopen: "file too short" / "invalid ELF header"
    env = dict(os.environ)
    env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (str(fake), env.get("LD_LIBRARY_PATH")) if p)
    env["PYOPENGL_PLATFORM"] = "egl"
    env.pop("PYGLET_HEADLESS", None)
    env.pop("DISPLAY", None)
    return env


NO_EGL = ctypes.util.find_library("EGL") is None


@pytest.mark.skipif(NO_EGL, reason="no libEGL on this machine (apt-get install libegl1)")
def test_renderer_imports_and_renders_with_egl_when_x11_cannot_load(tmp_path):
    env = _env_without_x11(tmp_path)
    p = subprocess.run([sys.executable, "-c", CHILD], env=env, cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["x11_error"], "the shadow libX11.so.6 did not stop an X11 load: the test would prove nothing"
    assert not r["libX11_mapped"]
    assert r["pyglet_modules"] == [], "pyglet was imported (its window module needs X11)"
    assert r["mask_px"] > 100 and r["rgb_max"] > 0 and 0.4 < r["depth_max"] < 0.5  # the box's near face at 0.45 m
    assert "not available" in r["viewer"]  # pyrender.Viewer is the stub, which says why


@pytest.mark.skipif(NO_EGL, reason="no libEGL on this machine (apt-get install libegl1)")
def test_without_the_stub_pyrender_needs_x11(tmp_path):
    """Control: in the same environment, pyrender's own import fails (so the test above checks the stub)."""
    p = subprocess.run([sys.executable, "-c", CONTROL], env=_env_without_x11(tmp_path), cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode != 0, "pyrender imported without X11: the stub is no longer needed (pyrender changed?)"
    assert "pyglet" in p.stderr
