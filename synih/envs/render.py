"""Headless MuJoCo rendering for robosuite: GL backend choice, context hygiene, cheap render.

Why this module exists:
- robosuite reads ``MUJOCO_GL`` when it is first imported, so the backend must be chosen before
  that: :func:`configure_gl_backend` runs when ``synih.envs`` is imported.
- robosuite never makes a sim's GL context current before rendering or freeing it. With several
  envs in one process, or after a hard reset (the old context is freed while the new one is
  current and deletes the new one's offscreen buffer: noise images), frames go wrong silently.
  :func:`activate` makes the right context current; call it before every robosuite call that
  renders or frees a sim.
- MSAA, shadows, reflections and the skybox cost ~2/3 of a render on llvmpipe and matter little
  at 84 px: :func:`apply_render_quality` turns them off on a context (``cheap=True``).
"""

from __future__ import annotations

import ctypes.util
import os

_CONFIGURED_ATTR = "_synih_render_quality"  # marker set on a configured robosuite render context


def configure_gl_backend() -> str:
    """Choose the headless GL backend before robosuite/mujoco are imported; return its name.

    An explicit ``MUJOCO_GL`` is respected. Otherwise EGL (Mesa llvmpipe on a CPU machine) when
    libEGL is present, else OSMesa (also setting ``PYOPENGL_PLATFORM=osmesa``, which PyOpenGL
    needs for it). Raises RuntimeError when neither library exists.
    """
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not backend:
        if ctypes.util.find_library("EGL"):
            backend = "egl"
        elif ctypes.util.find_library("OSMesa"):
            backend = "osmesa"
        else:
            raise RuntimeError(
                "no headless GL library found (need libEGL or libOSMesa): "
                "apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6"
            )
        os.environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def render_context(sim):
    """The offscreen render context of a robosuite ``MjSim`` (RuntimeError if it has none)."""
    ctx = getattr(sim, "_render_context_offscreen", None)
    if ctx is None:
        raise RuntimeError("robosuite sim has no offscreen render context (has_offscreen_renderer=False?)")
    return ctx


def activate(sim) -> None:
    """Make ``sim``'s GL context current in this thread (cheap; call before render/reset/free)."""
    render_context(sim).gl_ctx.make_current()


def apply_render_quality(sim, cheap: bool) -> bool:
    """Configure ``sim``'s render context once; return True if it was (re)configured now.

    ``cheap=True``: no multisampling (the MjrContext is rebuilt with ``offsamples = 0``; the
    model's own value is restored afterwards so the saved MJCF, a demo's ``model_file``, carries
    no render setting) and the reflection, shadow and skybox scene flags off. A context is marked when configured, so calling this after every robosuite reset
    only does work when robosuite created a new context (first use, hard reset, reload from XML).
    The marker lives on the context itself: holding a reference to it here would delay its
    freeing past the creation of the next one, which is exactly the noise-image bug.
    """
    import mujoco

    ctx = render_context(sim)
    if getattr(ctx, _CONFIGURED_ATTR, None) is not None:
        return False
    ctx.gl_ctx.make_current()
    if cheap:
        quality = sim.model.vis.quality
        samples, quality.offsamples = quality.offsamples, 0
        ctx.con.free()
        ctx._set_mujoco_context_and_buffers()  # robosuite's own rebuild (as in update_offscreen_size)
        quality.offsamples = samples
        for flag in (mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_SKYBOX):
            ctx.scn.flags[flag] = 0
    setattr(ctx, _CONFIGURED_ATTR, "cheap" if cheap else "default")
    return True
