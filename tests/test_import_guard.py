"""The import-order guard (issue 17, item 11): dm_control with EGL first, then the kit, must not segfault.

Each case runs in a fresh subprocess, since the crash (and the guard) depend on what the process imported.
"""

import os
import signal
import subprocess
import sys

import pytest

from components._import_guard import mesa_driver_loaded

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_python(code: str, mujoco_gl: str | None = "egl") -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("MUJOCO_GL", None)
    if mujoco_gl is not None:
        env["MUJOCO_GL"] = mujoco_gl
    return subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def egl_available() -> bool:
    """True if dm_control opens an EGL display with Mesa's driver here (the setting in which the crash happens)."""
    probe = run_python("from dm_control import suite; from components._import_guard import mesa_driver_loaded; "
                       "print(mesa_driver_loaded())")
    return probe.returncode == 0 and probe.stdout.strip() == "True"


needs_mesa_egl = pytest.mark.skipif(not egl_available(), reason="dm_control does not open a Mesa EGL display here")


@needs_mesa_egl
@pytest.mark.parametrize("package", ["components.envs", "components.loops", "components.io"])
@pytest.mark.parametrize("first", ["from dm_control import suite", "import torch; from dm_control import suite"])
def test_dm_control_with_egl_before_the_kit_raises_import_error_not_sigsegv(first, package):
    result = run_python(f"{first}; import {package}")
    assert result.returncode == 1, (result.returncode, result.stderr[-2000:])  # not -SIGSEGV
    assert result.returncode != -signal.SIGSEGV
    last_line = result.stderr.strip().splitlines()[-1]
    assert last_line.startswith("ImportError: cannot import " + package)
    assert "before dm_control" in last_line and "MUJOCO_GL=egl" in last_line


@needs_mesa_egl
@pytest.mark.parametrize("first", ["import components.envs", "import tensordict", "import torchrl"])
def test_the_kit_or_tensordict_before_dm_control_imports_and_renders(first):
    code = (f"{first}; from dm_control import suite; import components.envs; "
            "env = components.envs.make_env('cartpole-swingup', 1); "
            "print(env.render(height=8, width=8, index=0).shape)")
    result = run_python(code)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "(8, 8, 3)"


def test_dm_control_without_a_renderer_is_not_refused():
    # `import dm_control` opens no display yet; with MUJOCO_GL=disabled, suite opens none at all.
    for code, gl in [("import dm_control; import components.envs", "egl"),
                     ("from dm_control import suite; import components.envs", "disabled")]:
        result = run_python(code, mujoco_gl=gl)
        assert result.returncode == 0, (code, result.stderr[-2000:])


def test_mesa_driver_detection_reads_the_memory_map(tmp_path):
    maps = tmp_path / "maps"
    maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/x86_64-linux-gnu/libc.so.6\n")
    assert not mesa_driver_loaded(str(maps))
    maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so\n")
    assert mesa_driver_loaded(str(maps))
    assert not mesa_driver_loaded(str(tmp_path / "missing"))
