"""Headless OpenGL 4.3+ contexts through EGL (moderngl), and what the GL implementation reports.

Mesa llvmpipe serves the CPU machines (1x and 4x MSAA, no bindless textures); NVIDIA's driver
serves the GPU machines (up to 32x MSAA, bindless textures, fragment-shader interlock). The GL and
EGL libraries are taken from ``$CLVOX_GL_LIBGL`` / ``$CLVOX_GL_LIBEGL`` when set (machines whose
driver lacks glvnd's dispatch libraries), else the system's.
"""
from __future__ import annotations

import ctypes
import os
from functools import lru_cache

import numpy as np

from ..errors import DeviceError

GL_SAMPLES = 0x80A9
GL_SAMPLE_POSITION = 0x8E50
SAMPLE_COUNTS = (1, 2, 4, 8, 16, 32)


def create_context(require: int = 430):
    """A standalone moderngl context on EGL with at least GL ``require`` (e.g. 430 = 4.3)."""
    try:
        import moderngl
    except ImportError:
        raise DeviceError("the GL build needs moderngl: pip install 'clvox[gl]'") from None
    kw = {}
    for key, env in (("libgl", "CLVOX_GL_LIBGL"), ("libegl", "CLVOX_GL_LIBEGL")):
        if os.environ.get(env):
            kw[key] = os.environ[env]
    try:
        return moderngl.create_context(standalone=True, backend="egl", require=require, **kw)
    except Exception as exc:  # moderngl/glcontext raise plain Exceptions
        raise DeviceError(f"no OpenGL {require // 100}.{require % 100 // 10} context through EGL ({exc}); on Debian "
                          f"install libegl1 libegl-mesa0 libgl1-mesa-dri, or set CLVOX_GL_LIBGL/CLVOX_GL_LIBEGL")


@lru_cache(maxsize=None)
def gl_function(name: str, restype, *argtypes):
    """A GL entry point through eglGetProcAddress (works for core functions with glvnd too)."""
    libegl = os.environ.get("CLVOX_GL_LIBEGL") or "libEGL.so.1"
    egl = ctypes.CDLL(libegl)
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    ptr = egl.eglGetProcAddress(name.encode())
    if not ptr:
        raise DeviceError(f"the GL implementation has no {name}")
    return ctypes.CFUNCTYPE(restype, *argtypes)(ptr)


def renderer(ctx) -> str:
    """The GL renderer string, e.g. 'llvmpipe (LLVM 15.0.6, 256 bits)'."""
    with ctx:  # GL strings come from the current context
        return ctx.info["GL_RENDERER"]


def has_extension(ctx, name: str) -> bool:
    return name in ctx.extensions


def actual_samples(ctx, samples: int) -> int:
    """The sample count GL really gives a multisampled framebuffer asked for ``samples`` (0: none)."""
    with ctx:  # several contexts may live in one process: GL calls go to the current one
        return _actual_samples(ctx, samples)


def _actual_samples(ctx, samples: int) -> int:
    try:
        rb = ctx.renderbuffer((4, 4), components=4, samples=samples)
        fbo = ctx.framebuffer(color_attachments=[rb])
    except Exception:
        return 0
    try:
        fbo.use()
        n = ctypes.c_int(0)
        gl_function("glGetIntegerv", None, ctypes.c_uint, ctypes.POINTER(ctypes.c_int))(GL_SAMPLES, ctypes.byref(n))
        return n.value
    finally:
        fbo.release()
        rb.release()


def supported_sample_counts(ctx) -> list[int]:
    """The MSAA sample counts for which GL gives exactly that many samples (1 = no multisampling)."""
    counts = [1]
    for s in SAMPLE_COUNTS[1:]:
        if s <= ctx.max_samples and actual_samples(ctx, s) == s:
            counts.append(s)
    return counts


def sample_positions(ctx, samples: int) -> np.ndarray:
    """(samples, 2) float32 sample positions GL reports for a framebuffer of ``samples`` samples
    (``glGetMultisamplefv(GL_SAMPLE_POSITION)``), in [0, 1]^2 of the pixel, origin lower left."""
    if samples == 1:
        return np.array([[0.5, 0.5]], np.float32)
    with ctx:
        return _sample_positions(ctx, samples)


def _sample_positions(ctx, samples: int) -> np.ndarray:
    got = _actual_samples(ctx, samples)
    if got != samples:
        raise DeviceError(f"{renderer(ctx)} offers no {samples}x multisampling (gave {got}); "
                          f"it offers {supported_sample_counts(ctx)}")
    rb = ctx.renderbuffer((4, 4), components=4, samples=samples)
    fbo = ctx.framebuffer(color_attachments=[rb])
    try:
        fbo.use()
        fn = gl_function("glGetMultisamplefv", None, ctypes.c_uint, ctypes.c_uint, ctypes.POINTER(ctypes.c_float))
        out = np.zeros((samples, 2), np.float32)
        for i in range(samples):
            v = (ctypes.c_float * 2)()
            fn(GL_SAMPLE_POSITION, i, v)
            out[i] = v[0], v[1]
        return out
    finally:
        fbo.release()
        rb.release()
