"""The one renderer of rbpose: textured meshes seen through a pinhole camera ``K``, offscreen (EGL).

Conventions: the scene is expressed in the OpenCV camera frame (x right, y down, z forward, metres); each
item is placed by its ``T_cam_obj`` (4, 4); ``K`` is OpenCV's, with pixel centres at integer coordinates.
Internally the pyrender/OpenGL camera looks down −z with y up, so its pose in the OpenCV frame is
``diag(1, −1, −1, 1)``; OpenGL puts pixel centres at half-integers, hence the +0.5 on ``cx, cy``.

Usage::

    r = Renderer(640, 480, msaa=False)
    mesh = RenderMesh.from_object(get_object("006_mustard_bottle"))
    out = r.render([(mesh, T_cam_obj)], K)
    out.rgb (H, W, 3) uint8, out.depth (H, W) float32 m (0 = nothing), out.mask (H, W) uint16 (i + 1 = items[i])

One :class:`Renderer` owns one OpenGL context and is reused for thousands of renders (creating one costs
~0.2 s); it can be resized per call. Meshes are uploaded once per renderer and stay resident.

MSAA: pyrender hard-codes 4× multisampling; with ``msaa=False`` we make it allocate single-sample buffers
(a wrapper around ``glRenderbufferStorageMultisample`` in pyrender's module namespace, installed at import
time here; site-packages is untouched). That roughly doubles the speed on CPU (llvmpipe).

EGL is the platform (``PYOPENGL_PLATFORM=egl``, set by default before pyrender is imported). OSMesa is an
explicit fallback only: set ``PYOPENGL_PLATFORM=osmesa`` before anything imports OpenGL (it leaks memory).
Headless: pyrender's on-screen viewer (pyglet windows, hence libGL → libGLX → libX11) is replaced by a stub
before pyrender is imported, so offscreen rendering needs only libEGL and libOpenGL (no X11 libraries).
"""

from __future__ import annotations

import itertools
import os
import sys
import threading
import types
from collections.abc import Sequence
from dataclasses import dataclass, field

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402

__all__ = [
    "Renderer",
    "RenderMesh",
    "Rendered",
    "Light",
    "Lights",
    "RendererUnavailableError",
    "EGL_APT_PACKAGES",
    "opencv_to_opengl_camera_pose",
    "COLOUR_REVISION",
    "srgb_to_linear",
    "linear_to_srgb",
]

COLOUR_REVISION = 2
"""Bumped when the same mesh renders with other colours: the training-view cache is keyed by it and a trained
model records it (``model.json`` ``train_stats.render_colour_revision``). 2: vertex colours are sRGB, as texture
pixels are (revision 1 took them as linear light: lifted and washed out)."""

EGL_APT_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libopengl0 libgbm1"
# pose of the OpenGL camera (x right, y up, looking down −z) in the OpenCV camera frame
_CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])


class RendererUnavailableError(RuntimeError):
    """No OpenGL context could be created (EGL libraries missing or broken)."""


def opencv_to_opengl_camera_pose() -> np.ndarray:
    """(4, 4) pose of the OpenGL camera in the OpenCV camera frame (a flip of the y and z axes)."""
    return _CV_FROM_GL.copy()


# ---------------------------------------------------------------------------------------------------------
# pyrender import and the MSAA switch

_pyrender = None
_msaa_samples = 4  # read by the wrapper below while a framebuffer is (re)allocated
_open_renderers = 0  # Renderers alive in this process (they share one EGL display: Renderer.close)
_open_lock = threading.Lock()


def _import_pyrender():
    """Import pyrender once, installing the MSAA sample-count wrapper; clear error if GL is missing."""
    global _pyrender
    if _pyrender is not None:
        return _pyrender
    platform = os.environ.get("PYOPENGL_PLATFORM", "egl")
    _stub_pyrender_viewer()
    try:
        import pyrender
        import pyrender.renderer as pr_renderer
    except Exception as e:  # noqa: BLE001 - PyOpenGL raises various errors when libraries are missing
        raise RendererUnavailableError(_gl_help(platform, e)) from e
    original = pr_renderer.glRenderbufferStorageMultisample
    if not getattr(original, "_rbpose_wrapped", False):

        def storage_multisample(target, samples, internalformat, width, height):
            # pyrender always asks for 4 samples; use the sample count of the renderer being drawn.
            return original(target, _msaa_samples, internalformat, width, height)

        storage_multisample._rbpose_wrapped = True
        pr_renderer.glRenderbufferStorageMultisample = storage_multisample
    _pyrender = pyrender
    return pyrender


def _stub_pyrender_viewer() -> None:
    """Keep ``pyrender.viewer`` (never used by rbpose) from being imported: it builds on ``pyglet.window``, which
    loads libGL → libGLX → libX11 / libxcb even headless, so that ``import pyrender`` would fail on a machine
    without X11. A stub module stands in for it (``pyrender.Viewer`` raises when used); offscreen rendering then
    needs only libEGL and libOpenGL. Nothing is done when pyrender or its viewer was imported already."""
    if "pyrender" in sys.modules or "pyrender.viewer" in sys.modules:
        return
    stub = types.ModuleType("pyrender.viewer")
    stub.__doc__ = "Stand-in for pyrender.viewer installed by rbpose.scene.renderer (headless: no X11 needed)."

    class Viewer:
        def __init__(self, *args, **kwargs) -> None:
            raise RuntimeError("pyrender's on-screen Viewer is not available: rbpose.scene.renderer keeps "
                               "pyrender.viewer (pyglet windows, X11) from being imported")

    Viewer.__module__ = stub.__name__
    stub.Viewer = Viewer
    stub._rbpose_stub = True
    sys.modules[stub.__name__] = stub


def _gl_help(platform: str, err: BaseException) -> str:
    msg = f"cannot create an offscreen OpenGL context with PYOPENGL_PLATFORM={platform} ({type(err).__name__}: {err})."
    if platform == "egl":
        msg += (
            f"\nInstall the EGL/Mesa libraries: `apt-get install {EGL_APT_PACKAGES}`"
            " (on an NVIDIA machine the driver's libEGL_nvidia is used instead)."
            "\nAs an explicit fallback, PYOPENGL_PLATFORM=osmesa (needs libosmesa6; leaks memory) may work."
        )
    elif platform == "osmesa":
        msg += "\nInstall libosmesa6 (`apt-get install libosmesa6`), or use EGL (the default)."
    return msg


# ---------------------------------------------------------------------------------------------------------
# Lights


@dataclass(frozen=True)
class Light:
    """A light in the OpenCV camera frame.

    kind: ``directional`` (``direction`` = direction the light travels, (3,)) or ``point`` (``position`` (3,)
    in metres). ``color`` RGB in [0, 1]; ``intensity`` in pyrender units (W/m² directional, W point).
    """

    kind: str = "directional"
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 2.0
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in ("directional", "point"):
            raise ValueError(f"light kind must be 'directional' or 'point', got {self.kind!r}")
        if not np.isfinite(self.intensity) or self.intensity < 0:
            raise ValueError(f"light intensity must be finite and >= 0, got {self.intensity}")
        if self.kind == "directional" and np.linalg.norm(self.direction) == 0:
            raise ValueError("directional light needs a non-zero direction")


@dataclass(frozen=True)
class Lights:
    """Ambient light (RGB, [0, 1] per channel) plus any number of directional / point lights.

    The default (ambient 0.5 + a 2 W/m² light along the optical axis) shows textures close to their own
    colours (mean within ~5 % of the unlit texture).
    """

    ambient: tuple[float, float, float] = (0.5, 0.5, 0.5)
    lights: tuple[Light, ...] = (Light(),)


def _look_along(direction: np.ndarray, position: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) node pose whose −z axis points along ``direction`` (pyrender lights shine along −z)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z = -d
    up = np.array([0.0, -1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    if position is not None:
        T[:3, 3] = position
    return T


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded colours in [0, 1] (any shape) -> linear light (the IEC 61966-2-1 curve, as pyrender's
    shader applies to texture samples)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """The inverse of :func:`srgb_to_linear`: linear light in [0, 1] (any shape) -> sRGB-encoded."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


# ---------------------------------------------------------------------------------------------------------
# Meshes and results

_mesh_ids = itertools.count(1)


class RenderMesh:
    """A mesh prepared for rendering (built once per mesh, shared by any number of :class:`Renderer`s).

    Holds the metric ``trimesh.Trimesh`` (mesh frame, never centred). Each renderer uploads it to its own
    OpenGL context the first time it is drawn.
    """

    def __init__(self, mesh, name: str = "mesh") -> None:
        import trimesh

        if not isinstance(mesh, trimesh.Trimesh):
            raise TypeError(f"RenderMesh needs a trimesh.Trimesh, got {type(mesh).__name__}")
        if len(mesh.faces) == 0:
            raise ValueError(f"mesh {name!r} has no faces")
        if not np.all(np.isfinite(mesh.vertices)):
            raise ValueError(f"mesh {name!r} has non-finite vertices")
        self.trimesh = mesh
        self.name = name
        self.uid = next(_mesh_ids)

    @classmethod
    def from_trimesh(cls, mesh, name: str = "mesh") -> RenderMesh:
        """From a ``trimesh.Trimesh`` in metres (textured, vertex-coloured, or plain: then flat grey)."""
        return cls(mesh, name)

    @classmethod
    def from_object(cls, info, max_texture_px: int | None = 2048) -> RenderMesh:
        """From an :class:`~rbpose.scene.objects.ObjectInfo` (or a name / BOP id).

        ``max_texture_px`` caps the texture side (YCB textures are 4096²; 2048 is indistinguishable at
        640×480 and uploads 4× faster).
        """
        from rbpose.scene.objects import ObjectInfo, get_object, load_mesh

        if not isinstance(info, ObjectInfo):
            info = get_object(info)
        return cls(load_mesh(info, max_texture_px=max_texture_px), info.name)

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) float64 vertices in metres, mesh frame."""
        return np.asarray(self.trimesh.vertices)

    def __repr__(self) -> str:
        return f"RenderMesh({self.name!r}, {len(self.trimesh.faces)} faces)"


@dataclass
class Rendered:
    """Result of :meth:`Renderer.render`.

    rgb (H, W, 3) uint8; depth (H, W) float32 metres along the optical axis (0 where nothing was drawn);
    mask (H, W) uint16 (0 background, i + 1 where items[i] is the visible surface);
    K (3, 3) the intrinsics used; amodal_depth (N, H, W) float32 of each item drawn alone (only when
    requested with ``amodal=True``), so that ``amodal_depth[i] > 0`` is the unoccluded mask of items[i].
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    amodal_depth: np.ndarray | None = field(default=None, repr=False)

    def visible_fraction(self, i: int) -> float:
        """Visible pixels of items[i] over its unoccluded pixels (needs ``amodal=True``); 0 if not in view."""
        if self.amodal_depth is None:
            raise ValueError("render with amodal=True to get visible fractions")
        full = int(np.count_nonzero(self.amodal_depth[i] > 0))
        return 0.0 if full == 0 else min(1.0, int(np.count_nonzero(self.mask == i + 1)) / full)


def _check_K(K: np.ndarray) -> np.ndarray:
    from rbpose.proto.camera import Intrinsics  # the one rule for a camera matrix (finite, fx, fy > 0, no skew)

    return Intrinsics.from_K(K).K


def _check_pose(T: np.ndarray, i: int) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"items[{i}]: T_cam_obj must be a finite (4, 4) matrix, got shape {T.shape}")
    return T


# ---------------------------------------------------------------------------------------------------------
# Renderer


def _destroy_context_only(platform) -> None:
    """pyrender's EGL ``delete_context`` without ``eglTerminate`` (the display stays valid for the others)."""
    from OpenGL.EGL import eglDestroyContext

    if platform._egl_display is not None and platform._egl_context is not None:
        eglDestroyContext(platform._egl_display, platform._egl_context)
    platform._egl_context = None
    platform._egl_display = None


class Renderer:
    """Offscreen renderer (one OpenGL context), reusable and resizable.

    ``width, height``: default image size (px); ``msaa``: 4× multisampling (off is ~2× faster on CPU);
    ``znear, zfar``: clipping planes (m); ``bg_color``: RGB background in [0, 1].
    """

    def __init__(
        self,
        width: int,
        height: int,
        msaa: bool = False,
        znear: float = 0.01,
        zfar: float = 20.0,
        bg_color: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self._check_size(width, height)
        if not 0 < znear < zfar:
            raise ValueError(f"need 0 < znear < zfar, got {znear}, {zfar}")
        pyrender = _import_pyrender()
        self._pyrender = pyrender
        self.width, self.height = int(width), int(height)
        self._msaa = bool(msaa)
        self.znear, self.zfar = float(znear), float(zfar)
        global _msaa_samples
        _msaa_samples = 4 if self._msaa else 0
        try:
            self._offscreen = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as e:  # noqa: BLE001
            raise RendererUnavailableError(_gl_help(os.environ.get("PYOPENGL_PLATFORM", "egl"), e)) from e
        global _open_renderers
        with _open_lock:
            _open_renderers += 1
        self._scene = pyrender.Scene(bg_color=[*bg_color, 0.0], ambient_light=[0.3, 0.3, 0.3])
        self._camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=self.znear, zfar=self.zfar)
        self._scene.add(self._camera, pose=_CV_FROM_GL)
        self._meshes: dict[int, object] = {}  # RenderMesh.uid -> pyrender.Mesh (resident in this context)
        self._nodes: dict[int, list] = {}  # RenderMesh.uid -> nodes holding that mesh (first one kept)
        self._light_nodes: list = []
        self._lights: Lights | None = None
        self._closed = False

    # -- properties -----------------------------------------------------------------------------------
    @property
    def msaa(self) -> bool:
        """4× multisampling on/off; switching re-allocates the framebuffer."""
        return self._msaa

    @msaa.setter
    def msaa(self, value: bool) -> None:
        value = bool(value)
        if value != self._msaa:
            self._msaa = value
            r = self._offscreen._renderer
            self._offscreen._platform.make_current()
            r._delete_main_framebuffer()
            self._offscreen._platform.make_uncurrent()

    @staticmethod
    def _check_size(width: int, height: int) -> None:
        if int(width) != width or int(height) != height or width < 1 or height < 1 or width > 8192 or height > 8192:
            raise ValueError(f"image size must be integers in [1, 8192], got {width}x{height}")

    # -- scene management -----------------------------------------------------------------------------
    def _pr_mesh(self, mesh: RenderMesh):
        pm = self._meshes.get(mesh.uid)
        if pm is None:
            pm = self._pyrender.Mesh.from_trimesh(mesh.trimesh, smooth=True)
            for p in pm.primitives:
                # Opaque, diffuse-looking material: no blending passes, colours close to the texture's own.
                p.material.alphaMode = "OPAQUE"
                p.material.metallicFactor = 0.0
                p.material.roughnessFactor = 0.9
                p.material.doubleSided = True
                # trimesh's SimpleMaterial carries a 0.4 diffuse factor: the texture alone gives the colour.
                p.material.baseColorFactor = np.ones(4)
                if p.color_0 is not None:
                    # Vertex colours are stored sRGB-encoded, like texture pixels; pyrender decodes texture
                    # samples to linear light before lighting but multiplies the lit colour by the raw vertex
                    # colour, then encodes the result (pow 1/2.2): a dark scan rendered lifted and washed out
                    # (LM-O's ape: vertex colour (150, 55, 56) -> (189, 118, 119)). Decode them here.
                    rgba = np.array(p.color_0, dtype=np.float64)
                    rgba[:, :3] = srgb_to_linear(rgba[:, :3])
                    p.color_0 = rgba.astype(np.float32)
            self._meshes[mesh.uid] = pm
            self._nodes[mesh.uid] = []
        return pm

    def _set_items(self, items: Sequence[tuple[RenderMesh, np.ndarray]]) -> list:
        """Place the items; return one node per item. Unused meshes stay resident but invisible."""
        used: dict[int, int] = {}
        nodes = []
        for i, (mesh, T) in enumerate(items):
            if not isinstance(mesh, RenderMesh):
                raise TypeError(f"items[{i}][0] must be a RenderMesh, got {type(mesh).__name__}")
            T = _check_pose(T, i)
            pm = self._pr_mesh(mesh)
            k = used.get(mesh.uid, 0)
            pool = self._nodes[mesh.uid]
            if k == len(pool):
                pool.append(self._scene.add(pm, pose=T))
            else:
                if self._scene.has_node(pool[k]):
                    self._scene.set_pose(pool[k], T)
                else:
                    pool[k].matrix = T
                    self._scene.add_node(pool[k])
            used[mesh.uid] = k + 1
            nodes.append(pool[k])
            pm.is_visible = True
        for uid, pool in self._nodes.items():
            n_used = used.get(uid, 0)
            self._meshes[uid].is_visible = n_used > 0
            # Remove surplus nodes, but keep the first so that the mesh stays resident in the context.
            for node in pool[max(n_used, 1):]:
                if self._scene.has_node(node):
                    self._scene.remove_node(node)
            if not self._scene.has_node(pool[0]):
                self._scene.add_node(pool[0])
        return nodes

    def _set_lights(self, lights: Lights) -> None:
        if lights == self._lights:
            return
        pr = self._pyrender
        for n in self._light_nodes:
            self._scene.remove_node(n)
        self._light_nodes = []
        amb = np.asarray(lights.ambient, dtype=np.float64)
        if amb.shape != (3,) or not np.all(np.isfinite(amb)) or np.any(amb < 0):
            raise ValueError(f"ambient must be 3 non-negative numbers, got {lights.ambient!r}")
        self._scene.ambient_light = np.append(amb, 1.0)
        for light in lights.lights:
            if light.kind == "directional":
                pl = pr.DirectionalLight(color=np.asarray(light.color), intensity=light.intensity)
                pose = _look_along(np.asarray(light.direction))
            else:
                pl = pr.PointLight(color=np.asarray(light.color), intensity=light.intensity)
                pose = np.eye(4)
                pose[:3, 3] = light.position
            self._light_nodes.append(self._scene.add(pl, pose=pose))
        self._lights = lights

    def forget(self, mesh: RenderMesh) -> None:
        """Release this renderer's GPU copy of ``mesh`` (it is re-uploaded if drawn again)."""
        for node in self._nodes.pop(mesh.uid, []):
            if self._scene.has_node(node):
                self._scene.remove_node(node)
        self._meshes.pop(mesh.uid, None)

    # -- rendering ------------------------------------------------------------------------------------
    def _draw(self, flags):
        global _msaa_samples
        _msaa_samples = 4 if self._msaa else 0
        return self._offscreen.render(self._scene, flags=flags)

    def render(
        self,
        items: Sequence[tuple[RenderMesh, np.ndarray]],
        K: np.ndarray,
        width: int | None = None,
        height: int | None = None,
        lights: Lights | None = None,
        flat: bool = False,
        amodal: bool = False,
        depth_only: bool = False,
    ) -> Rendered:
        """Render ``items`` = [(RenderMesh, T_cam_obj (4, 4) metres)] through ``K`` (3, 3).

        ``width, height`` override the default size for this call. ``lights``: None = :class:`Lights` default.
        ``flat``: unlit colours as stored, texture and vertex colours alike (faster). ``amodal``: also render
        each item alone, giving :attr:`Rendered.amodal_depth`. ``depth_only``: skip colour (``rgb`` is all
        zeros; faster). The mask costs one extra depth pass per item when there is more than one item.
        """
        if self._closed:
            raise RuntimeError("renderer is closed")
        K = _check_K(K)
        w = self.width if width is None else width
        h = self.height if height is None else height
        self._check_size(w, h)
        pr = self._pyrender
        self._offscreen.viewport_width, self._offscreen.viewport_height = int(w), int(h)
        self._camera.fx, self._camera.fy = K[0, 0], K[1, 1]
        self._camera.cx, self._camera.cy = K[0, 2] + 0.5, K[1, 2] + 0.5  # OpenGL pixel centres at +0.5
        self._set_lights(Lights() if lights is None else lights)
        nodes = self._set_items(items)
        n = len(items)

        flags = pr.RenderFlags.NONE
        if flat:
            flags |= pr.RenderFlags.FLAT
        if depth_only:
            depth = np.asarray(self._draw(pr.RenderFlags.DEPTH_ONLY), dtype=np.float32)
            rgb = np.zeros((h, w, 3), np.uint8)
        elif n == 0:
            rgb = np.zeros((h, w, 3), np.uint8)
            bg = np.asarray(self._scene.bg_color[:3])
            rgb[:] = np.round(np.clip(bg, 0, 1) * 255).astype(np.uint8)
            depth = np.zeros((h, w), np.float32)
        else:
            rgb, depth = self._draw(flags)
            rgb = np.ascontiguousarray(rgb)
            depth = np.asarray(depth, dtype=np.float32)

        amodal_depth = None
        if n == 1:
            mask = (depth > 0).astype(np.uint16)
            if amodal:
                amodal_depth = depth[None].copy()
        elif n == 0:
            mask = np.zeros((h, w), np.uint16)
            if amodal:
                amodal_depth = np.zeros((0, h, w), np.float32)
        else:
            amodal_depth = self._amodal_depths(items, nodes, (h, w))
            # The visible item at a pixel is the nearest one (what the z-buffer kept).
            z = np.where(amodal_depth > 0, amodal_depth, np.inf)
            nearest = np.argmin(z, axis=0)
            mask = np.where(depth > 0, nearest + 1, 0).astype(np.uint16)
            if not amodal:
                amodal_depth = None
        if flat and not depth_only:
            self._encode_flat_vertex_colours(items, rgb, mask)
        return Rendered(rgb=rgb, depth=depth, mask=mask, K=K.copy(), amodal_depth=amodal_depth)

    def _encode_flat_vertex_colours(self, items, rgb: np.ndarray, mask: np.ndarray) -> None:
        """The flat shader writes its colour unencoded: texture pixels come out as stored, the decoded vertex
        colours (:meth:`_pr_mesh`) in linear light. Encode those pixels back, in place (±2 levels of 8 bits)."""
        for i, (mesh, _) in enumerate(items):
            if not any(p.color_0 is not None for p in self._meshes[mesh.uid].primitives):
                continue
            px = mask == i + 1
            rgb[px] = np.round(np.clip(linear_to_srgb(rgb[px] / 255.0), 0, 1) * 255).astype(np.uint8)

    def _amodal_depths(self, items, nodes, hw) -> np.ndarray:
        """Depth (N, H, W) of each item drawn alone."""
        pr = self._pyrender
        out = np.zeros((len(items),) + hw, np.float32)
        all_nodes = set(nodes)
        for i, (mesh, _) in enumerate(items):
            for uid, pm in self._meshes.items():
                pm.is_visible = uid == mesh.uid
            # other instances of the same mesh must be taken out while item i is drawn alone
            removed = [nd for nd in all_nodes if nd is not nodes[i] and nd.mesh is nodes[i].mesh]
            for nd in removed:
                self._scene.remove_node(nd)
            out[i] = self._draw(pr.RenderFlags.DEPTH_ONLY)
            for nd in removed:
                self._scene.add_node(nd)
        used = {m.uid for m, _ in items}
        for uid, pm in self._meshes.items():
            pm.is_visible = uid in used
        return out

    def close(self) -> None:
        """Free the OpenGL context (the renderer cannot be used afterwards).

        Every renderer of a process shares one EGL display, and pyrender's ``delete`` terminates it, which
        invalidates the other renderers' contexts (measured: ``EGL_BAD_DISPLAY`` at their next render). So while
        other renderers are open only this one's context is destroyed; the last one to close terminates."""
        global _open_renderers
        if not self._closed:
            self._closed = True
            with _open_lock:
                _open_renderers -= 1
                others = _open_renderers > 0
            platform = getattr(self._offscreen, "_platform", None)
            if others and hasattr(platform, "_egl_display"):
                platform.delete_context = types.MethodType(_destroy_context_only, platform)
            try:
                self._offscreen.delete()
            except Exception:  # noqa: BLE001 - context may already be gone at interpreter exit
                pass

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass

