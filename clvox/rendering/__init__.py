"""Rendering a Mitsuba 3 scene (``clvox.render`` and ``clvox render``), always in a child process.

Mitsuba's variant is process-wide, and an LLVM library that Dr.Jit cannot use aborts the whole
process on the first render (measured: LLVM 15 and 16 do; Debian's ``libllvm19`` works). So
every render runs in ``python -m clvox.rendering.mitsuba_child`` and the image comes back as a file.

Variant choice (``variant=None``): ``llvm_ad_rgb`` when a probe render in a child process works
and the scene has at most :data:`LLVM_MAX_MEDIA` media (its compile time grows with the number
of media: 20 s for 64, 159 s for 512 measured on two cores); otherwise ``scalar_rgb``. The probe
pins ``DRJIT_LIBLLVM_PATH`` to an LLVM 19 library where one is installed, unless the caller
set that variable. If an LLVM render dies anyway, the render is redone with ``scalar_rgb``.
Every decision is reported through ``log`` (stderr by default).

Images are linear RGB float32 arrays (H, W, 3), row 0 at the top (the :mod:`clvox.types.camera`
convention). Samples are taken in equal passes (``passes``), so progress can be shown and the
LLVM kernel is compiled once: the child reports ``PROGRESS_TAG done total`` lines on its stdout
after loading the scene (done 0) and after each pass.
"""
from __future__ import annotations

import functools
import glob
import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable

import numpy as np

from ..checks import callback, fail, instance, nonnegative_int, positive, positive_int
from ..errors import ClvoxError, InputError
from ..files import atomic_path

VARIANTS = ("llvm_ad_rgb", "scalar_rgb")
LLVM_MAX_MEDIA = 128
PROBE_TIMEOUT_S = 300
ENV_LLVM = "DRJIT_LIBLLVM_PATH"
PROGRESS_TAG = "clvox-render-progress"


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def llvm_candidates() -> list[str | None]:
    """LLVM libraries to try for Dr.Jit: the user's ``DRJIT_LIBLLVM_PATH``, else LLVM 19 builds, then Dr.Jit's own search (None)."""
    if os.environ.get(ENV_LLVM):
        return [os.environ[ENV_LLVM]]
    found = []
    for pattern in ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19*", "/usr/lib/x86_64-linux-gnu/libLLVM-19*.so*",
                    "/usr/lib/llvm-19/lib/libLLVM*.so*", "/usr/lib/aarch64-linux-gnu/libLLVM.so.19*",
                    "/usr/lib/aarch64-linux-gnu/libLLVM-19*.so*"):
        found += sorted(glob.glob(pattern))
    return list(dict.fromkeys(found)) + [None]


def _child_env(llvm: str | None) -> dict:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])  # the directory holding the clvox package
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if llvm:
        env[ENV_LLVM] = llvm
    return env


@functools.lru_cache(maxsize=None)
def probe_llvm() -> tuple[str | None, bool, str]:
    """(library, works, reason): whether ``llvm_ad_rgb`` renders a tiny volume in a child process."""
    reasons = []
    for lib in llvm_candidates():
        try:
            r = subprocess.run([sys.executable, "-m", "clvox.rendering.mitsuba_child", "--probe"], env=_child_env(lib),
                               capture_output=True, text=True, timeout=PROBE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            reasons.append(f"{lib or 'default LLVM'}: probe timed out")
            continue
        if r.returncode == 0 and "probe ok" in r.stdout:
            return lib, True, f"llvm_ad_rgb works here (LLVM: {lib or 'Dr.Jit default search'})"
        why = _death(r.returncode) or (r.stderr.strip().splitlines() or ["no output"])[-1]
        reasons.append(f"{lib or 'default LLVM'}: {why}")
    return None, False, "llvm_ad_rgb does not run here (" + "; ".join(reasons) + ")"


def _death(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return ""


def count_media(scene_xml: str | os.PathLike) -> int:
    """Number of ``medium`` elements in a Mitsuba scene file."""
    path = Path(scene_xml)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise InputError(f"{path}: no such scene file") from None
    except ET.ParseError as exc:
        raise InputError(f"{path}: not a readable XML scene ({exc})") from None
    if root.tag != "scene":
        raise InputError(f"{path}: not a Mitsuba scene (root element <{root.tag}>)")
    return sum(1 for _ in root.iter("medium"))


def choose_variant(scene_xml: str | os.PathLike, variant: str | None = None,
                   log: Callable[[str], None] = _stderr) -> tuple[str, str | None]:
    """(variant, LLVM library) for rendering ``scene_xml``; ``variant`` forces one (see the module docs)."""
    n_media = count_media(scene_xml)
    if variant not in (None, "auto"):
        if not isinstance(variant, str) or not variant.replace("_", "").isalnum():
            raise InputError(f"variant must be a Mitsuba variant name such as {', '.join(VARIANTS)}; got {variant!r}")
        lib = None
        if variant.startswith("llvm"):
            lib, ok, why = probe_llvm()
            if not ok:
                raise InputError(f"variant {variant} was asked for, but {why}")
        log(f"render: variant {variant} (as asked)")
        return variant, lib
    if n_media > LLVM_MAX_MEDIA:
        log(f"render: variant scalar_rgb: the scene has {n_media} media and llvm_ad_rgb would compile for minutes "
            f"(> {LLVM_MAX_MEDIA}; export with merge=True for fewer)")
        return "scalar_rgb", None
    lib, ok, why = probe_llvm()
    if ok:
        log(f"render: variant llvm_ad_rgb: {why}, {n_media} media")
        return "llvm_ad_rgb", lib
    log(f"render: variant scalar_rgb (fallback): {why}")
    return "scalar_rgb", None


def split_passes(spp: int, max_passes: int = 8) -> tuple[int, int]:
    """(passes, spp per pass): the most equal passes, at most ``max_passes``, that divide ``spp``."""
    n = max(d for d in range(1, min(max_passes, spp) + 1) if spp % d == 0)
    return n, spp // n


def render(scene_xml: str | os.PathLike, spp: int | None = None, variant: str | None = None, *, seed: int = 0,
           passes: int = 8, progress: bool | Callable[[int, int], None] = False,
           log: Callable[[str], None] | None = None, info: dict | None = None,
           timeout: float | None = None) -> np.ndarray:
    """Render ``scene_xml`` with Mitsuba 3: linear RGB float32 (H, W, 3), row 0 at the top.

    ``spp`` overrides the scene's sample count; ``variant`` forces a Mitsuba variant (default:
    chosen as the module docstring says). ``progress``: True prints a line per pass on stderr; a
    callable is called as ``progress(done, total)`` in passes, with done 0 once the scene is
    loaded (the first pass, which includes LLVM's compile, is the longest).
    ``info``, when given, receives the variant, the reasons and the child's timings (seconds:
    ``load_s``, ``first_pass_s`` -- which includes LLVM's compile -- and ``render_s``).
    """
    if not isinstance(scene_xml, (str, os.PathLike)) or isinstance(os.fspath(scene_xml), bytes):
        fail("scene_xml", "a file path (str or os.PathLike)", scene_xml, "render")
    if spp is not None:
        spp = positive_int("spp", spp)
    if variant is not None:
        instance("variant", variant, str, f"None, 'auto' or a Mitsuba variant name such as {', '.join(VARIANTS)}")
    seed, passes = nonnegative_int("seed", seed), positive_int("passes", passes)
    if not (isinstance(progress, bool) or callable(progress)):
        fail("progress", "True, False or a function", progress)
    callback("log", log)
    if info is not None:
        instance("info", info, dict, "None or a dict")
    if timeout is not None:
        positive("timeout", timeout, unit="seconds")
    path = Path(scene_xml)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a scene file")
    if not path.is_file():
        raise InputError(f"{path}: no such scene file")
    if importlib.util.find_spec("mitsuba") is None:
        raise ClvoxError("Mitsuba 3 is not installed (pip install mitsuba, or clvox[mitsuba])")
    notes: list[str] = []

    def say(msg: str) -> None:
        notes.append(msg)
        if log is not None:
            log(msg)
        elif progress:
            _stderr(msg)

    chosen, lib = choose_variant(path, variant, log=say)
    try:
        img, timings = _render_child(path, chosen, lib, spp, seed, passes, progress, timeout)
    except _ChildDied as exc:
        if variant not in (None, "auto") or chosen == "scalar_rgb":
            raise ClvoxError(f"{path}: the {chosen} render {exc}") from None
        say(f"render: llvm_ad_rgb render {exc}; rendering again with scalar_rgb")
        chosen = "scalar_rgb"
        img, timings = _render_child(path, chosen, None, spp, seed, passes, progress, timeout)
    if info is not None:
        info.update(variant=chosen, llvm_library=lib if chosen.startswith("llvm") else None, notes=notes, **timings)
    return img


class _ChildDied(Exception):
    pass


def _pass_lines(variant: str) -> Callable[[int, int], None]:
    """``progress=True``: a line per pass on stderr, with the seconds since the scene was loaded
    and an estimate of the rest."""
    start = [time.perf_counter()]

    def show(done: int, total: int) -> None:
        if done == 0:
            start[0] = time.perf_counter()
            _stderr(f"render: {variant} scene loaded; {total} passes (the first includes the compile)")
            return
        spent = time.perf_counter() - start[0]
        left = f", ~{spent / done * (total - done):.0f} s left" if done < total else ""
        _stderr(f"render: {variant} pass {done}/{total} {spent:.1f} s{left}")

    return show


def _render_child(path: Path, variant: str, lib: str | None, spp, seed: int, passes: int, progress,
                  timeout: float | None) -> tuple[np.ndarray, dict]:
    report = _pass_lines(variant) if progress is True else (progress or None)
    with tempfile.TemporaryDirectory(prefix="clvox-render-") as tmp:
        out, stats, errors = Path(tmp) / "image.npy", Path(tmp) / "timings.json", Path(tmp) / "stderr.txt"
        cmd = [sys.executable, "-m", "clvox.rendering.mitsuba_child", str(path.resolve()), "--variant", variant,
               "--seed", str(int(seed)), "--passes", str(int(passes)), "--out", str(out), "--timings", str(stats)]
        if spp is not None:
            cmd += ["--spp", str(int(spp))]
        with open(errors, "w") as err, subprocess.Popen(cmd, env=_child_env(lib), stdout=subprocess.PIPE,
                                                         stderr=None if report else err, text=True) as proc:
            # with progress shown, Mitsuba's own warnings reach the user's stderr as they come
            expired = threading.Event()
            timer = None
            if timeout is not None:
                timer = threading.Timer(timeout, lambda: (expired.set(), proc.kill()))
                timer.start()
            said = []
            try:
                for line in proc.stdout:
                    words = line.split()
                    if len(words) == 3 and words[0] == PROGRESS_TAG:
                        if report:
                            report(int(words[1]), int(words[2]))
                    elif line.strip():
                        said.append(line.strip())
                rc = proc.wait()
            except BaseException:
                proc.kill()
                raise
            finally:
                if timer is not None:
                    timer.cancel()
        if expired.is_set():
            raise ClvoxError(f"{path}: the {variant} render ran past {timeout} s")
        if rc == 2:
            raise InputError(f"{path}: {said[-1] if said else 'Mitsuba could not load the scene'}")
        if rc != 0 or not out.is_file():
            tail = errors.read_text().strip().splitlines()[-1:] if not report else []
            raise _ChildDied((_death(rc) or f"exited with status {rc}") + (f" ({tail[0]})" if tail else ""))
        return np.load(out), json.loads(stats.read_text())


# -- image files -------------------------------------------------------------------------------

def write_exr(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a linear RGB float32 (H, W, 3) image as OpenEXR (ZIP compressed), atomically."""
    import OpenEXR

    img = np.ascontiguousarray(image, dtype=np.float32)  # OpenEXR ignores strides
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"an RGB image is (H, W, 3), got shape {img.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, {"RGB": img}) as f:
            f.write(str(tmp))


#: Auto-exposure key: the log-average luminance of the covered pixels is scaled to this mid grey
#: (the "key" of Reinhard et al., Photographic Tone Reproduction, 2002).
EXPOSURE_KEY = 0.18
LUMINANCE = (0.2126, 0.7152, 0.0722)  # linear Rec. 709 / sRGB primaries


def auto_exposure(image: np.ndarray) -> float:
    """Stops (a power of two) that bring the log-average luminance of ``image``'s covered pixels
    (luminance > 0: clvox exports hide the emitters, so the background is exactly black) to
    :data:`EXPOSURE_KEY`; 0 for an image without any."""
    lum = np.asarray(image, np.float64)[..., :3] @ np.asarray(LUMINANCE)
    covered = lum[np.isfinite(lum) & (lum > 0)]
    if covered.size == 0:
        return 0.0
    return float(np.log2(EXPOSURE_KEY / np.exp(np.mean(np.log(covered)))))


def to_srgb8(image: np.ndarray, exposure: float = 0.0) -> np.ndarray:
    """Linear RGB -> 8-bit sRGB, scaled by 2^exposure and clipped to [0, 1]."""
    x = np.clip(np.nan_to_num(np.asarray(image, np.float64)) * 2.0 ** exposure, 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.rint(s * 255).astype(np.uint8)


def write_png(path: str | os.PathLike, image: np.ndarray, exposure: float = 0.0) -> None:
    """Write an sRGB 8-bit PNG of a linear RGB image (see :func:`to_srgb8`), atomically."""
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(to_srgb8(image, exposure)).save(tmp, format="PNG")
