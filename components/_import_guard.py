"""A check that turns a known import-order segfault into an ``ImportError`` with a way out.

The crash: once an EGL display is open with Mesa's driver (``dm_control.suite`` or
``dm_control.mujoco`` imported with ``MUJOCO_GL=egl``, or a ``mujoco.egl.GLContext`` created), the
driver has loaded Mesa's ``libLLVM``; importing ``triton`` after that dies with SIGSEGV in
``libtriton.so``'s static initialisers (its bundled LLVM binds to Mesa's LLVM symbols). The kit
imports triton through ``tensordict``, so ``from dm_control import suite; import components.envs``
crashes, while the opposite order works. Measured on the project's machine (Mesa llvmpipe, triton 3.8):

* crashes: ``from dm_control import suite`` (egl) or an open ``mujoco.egl.GLContext``, then
  ``import triton`` / ``tensordict`` / ``torchrl`` / ``components.envs``; ``import torch`` first
  does not help (torch does not import triton, tensordict does);
* works: ``import dm_control`` alone (no renderer yet), ``import triton`` (or tensordict, torchrl, the
  kit) before dm_control, ``MUJOCO_GL`` unset or ``glfw`` without a display (no EGL display opened),
  loading ``libEGL`` or ``libLLVM`` with ctypes without opening a display.

So what predicts the crash is "Mesa's driver is loaded in this process and triton is not yet imported",
not "dm_control is imported": :func:`check_import_order` tests exactly that, by reading the process's
memory map (Linux; elsewhere there is no Mesa EGL and nothing to check). An NVIDIA EGL driver, which
does not bring Mesa's LLVM, is not refused.
"""

from __future__ import annotations

import sys

__all__ = ["check_import_order", "mesa_driver_loaded"]

_MESA_DRIVER_MARKERS = ("_dri.so", "libgallium")
"""Substrings of the file names of Mesa's drivers (``swrast_dri.so``, ``iris_dri.so``, ...; Mesa 24+
ships them as ``libgallium-<version>.so``)."""


def mesa_driver_loaded(maps_path: str = "/proc/self/maps") -> bool:
    """True if a Mesa OpenGL/EGL driver is mapped into this process (False where ``maps_path`` does not exist)."""
    try:
        with open(maps_path, encoding="utf-8", errors="replace") as maps:
            return any(marker in line for line in maps for marker in _MESA_DRIVER_MARKERS)
    except OSError:
        return False


def check_import_order(package: str) -> None:
    """Raise ``ImportError`` if importing ``package`` now would load triton after Mesa's EGL driver (a SIGSEGV).

    Call it at the top of a package that imports tensordict or torchrl, before those imports.

    Raises:
        ImportError: triton is not imported yet and Mesa's driver is already loaded (typically
            ``from dm_control import suite`` with ``MUJOCO_GL=egl`` came first). The message says what to do.
    """
    if "triton" in sys.modules or not mesa_driver_loaded():
        return
    raise ImportError(
        f"cannot import {package} now: an EGL display is already open with Mesa's driver (e.g. dm_control was "
        "imported with MUJOCO_GL=egl), and importing tensordict next loads triton, whose LLVM crashes against "
        f"Mesa's (segmentation fault). Import {package} (or tensordict/torchrl; torch alone is not enough) "
        "before dm_control, e.g. `import components.envs` first, then `from dm_control import suite`."
    )
