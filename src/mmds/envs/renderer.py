"""One-pass RGB + depth (+ optional segmentation) rendering of dm_control physics.

``physics.render()`` builds a new ``Camera`` (and a 1000-geom ``MjvScene``) on every call and
needs a second full render for depth. :class:`OnePassRenderer` keeps one scene, one MuJoCo
camera per view and reused pixel buffers, renders each view once with ``mjr_render`` and
reads colour and depth together with ``mjr_readPixels``: the same pixels as
``physics.render`` at the cost of one RGB render. Segmentation (geom ids) needs its own pass
with MuJoCo's segmentation flags and is only done when asked.

Visual profiles:

* ``fast``: no multisampling (``offsamples = 0``), shadows and reflections off. ~15x cheaper
  on software rendering, and depth at silhouettes is exact (no blending by multisampling).
* ``standard``: stock dm_control look (4x multisampling, shadows, reflections), for
  comparison with published pixel-RL numbers. Depth at object edges is blended by
  multisampling there.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control.mujoco import wrapper  # noqa: E402

from mmds.errors import choose  # noqa: E402

PROFILES = ("fast", "standard")
#: Set once this process has opened an OpenGL context: a process with one must not fork workers.
gl_context_opened = False
_FAST_FLAGS_OFF = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION)


def profile_render_flags(profile: str) -> dict:
    """The ``render_flag_overrides`` (for ``physics.render``) that a profile implies."""
    if profile not in PROFILES:
        raise choose("visual profile", profile, PROFILES)
    return {flag: False for flag in _FAST_FLAGS_OFF} if profile == "fast" else {}


def apply_profile_to_model(physics, profile: str) -> None:
    """Set the model-level quality settings of ``profile`` (before any rendering context exists)."""
    profile_render_flags(profile)
    if profile == "fast":
        if physics.model.vis.quality.offsamples != 0 and physics._contexts is not None:
            physics._free_rendering_contexts()  # contexts bake in multisampling: rebuild them
            physics._contexts = None
        physics.model.vis.quality.offsamples = 0


def clip_planes(model) -> tuple[float, float]:
    """Near and far clipping planes in metres (MuJoCo: ``znear`` / ``zfar`` times the model extent)."""
    extent = model.stat.extent
    return float(model.vis.map.znear * extent), float(model.vis.map.zfar * extent)


@dataclass
class Frame:
    """One rendered view: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres,
    ``segmentation`` (H, W) int32 geom ids (-1: background or a non-geom object)."""

    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    segmentation: np.ndarray | None = None


class OnePassRenderer:
    """Renders fixed cameras of one dm_control ``Physics`` into reused buffers."""

    def __init__(self, physics, camera_ids: list[int], height: int, width: int, profile: str = "fast"):
        global gl_context_opened
        gl_context_opened = True
        self.physics = physics
        self.height, self.width = int(height), int(width)
        self.profile = profile
        apply_profile_to_model(physics, profile)
        model = physics.model
        self._scene = wrapper.MjvScene(model=model)
        for flag, value in profile_render_flags(profile).items():
            self._scene.flags[flag] = value
        self._option = wrapper.MjvOption()
        self._perturb = wrapper.MjvPerturb()
        self._cams = {}
        for cid in camera_ids:
            cam = wrapper.MjvCamera()
            if cid == -1:
                cam.type = mujoco.mjtCamera.mjCAMERA_FREE
                mujoco.mjv_defaultFreeCamera(model._model, cam)
            else:
                cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
                cam.fixedcamid = cid
            self._cams[cid] = cam
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._depth = np.empty((self.height, self.width), dtype=np.float32)
        self._seg = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._near, self._far = clip_planes(model)
        with physics.contexts.gl.make_current() as ctx:
            ctx.call(mujoco.mjr_setBuffer, mujoco.mjtFramebuffer.mjFB_OFFSCREEN, physics.contexts.mujoco.ptr)

    @property
    def near_far(self) -> tuple[float, float]:
        """Clipping planes in metres."""
        return self._near, self._far

    def render(self, camera_id: int, rgb: bool = True, depth: bool = True, segmentation: bool = False) -> Frame:
        """Render one view; returned arrays are fresh copies (top row first)."""
        p = self.physics
        scene = self._scene
        mujoco.mjv_updateScene(
            p.model.ptr,
            p.data.ptr,
            self._option.ptr,
            self._perturb.ptr,
            self._cams[camera_id].ptr,
            mujoco.mjtCatBit.mjCAT_ALL,
            scene.ptr,
        )
        out = Frame()
        ctx_ptr = p.contexts.mujoco.ptr
        with p.contexts.gl.make_current() as ctx:
            if rgb or depth:
                ctx.call(self._draw, ctx_ptr, self._rgb if rgb else None, self._depth if depth else None)
            if segmentation:
                flags = scene.flags
                saved = (flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR])
                flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
                try:
                    ctx.call(self._draw, ctx_ptr, self._seg, None)
                finally:
                    flags[mujoco.mjtRndFlag.mjRND_SEGMENT], flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = saved
        if rgb:
            out.rgb = self._rgb[::-1].copy()
        if depth:
            # OpenGL depth buffer -> metres (dm_control's mapping for its context).
            z = self._depth[::-1]
            out.depth = (self._near / (1.0 - z * (1.0 - self._near / self._far))).astype(np.float32)
        if segmentation:
            out.segmentation = self._decode_segmentation(self._seg[::-1])
        return out

    def _draw(self, ctx_ptr, rgb_buf, depth_buf) -> None:
        mujoco.mjr_render(self._rect, self._scene.ptr, ctx_ptr)
        mujoco.mjr_readPixels(rgb_buf, depth_buf, self._rect, ctx_ptr)

    def _decode_segmentation(self, img: np.ndarray) -> np.ndarray:
        """ID-colour image -> geom id per pixel (-1 for background and non-geom objects)."""
        c = img.astype(np.int32)
        segimage = c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)
        scene = self._scene
        lut = np.full(scene.ngeom + 1, -1, dtype=np.int32)  # index 0: background
        geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.segid >= 0 and g.objtype == geom_type:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(segimage, 0, scene.ngeom)]
