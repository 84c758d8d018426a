"""slotmim_core.robots.rendering: render settings and the import order a software GL context needs."""

from __future__ import annotations

import importlib
import importlib.util
import sys

from slotmim_core.robots import rendering


def test_mujoco_defaults_are_mujocos_own_quality_settings():
    settings = rendering.RenderSettings.mujoco_defaults(64, 48)
    assert settings == rendering.RenderSettings(64, 48, shadows=True, reflections=True, multisamples=4)
    assert rendering.RenderSettings.from_dict(settings.to_dict()) == settings and settings.output_size == (64, 48)


def test_triton_first_without_triton_and_with_a_broken_install(tmp_path, monkeypatch):
    """No triton on the path: nothing is imported. A triton whose import fails is left to torch (no error here)."""
    monkeypatch.delitem(sys.modules, "triton", raising=False)
    monkeypatch.setattr(sys, "path", [str(tmp_path)])  # not the venv's site-packages
    importlib.invalidate_caches()
    rendering.import_triton_first()
    assert "triton" not in sys.modules
    (tmp_path / "triton").mkdir()
    (tmp_path / "triton" / "__init__.py").write_text("raise ImportError('a broken triton install')\n")
    importlib.invalidate_caches()
    rendering.import_triton_first()
    assert "triton" not in sys.modules  # its import was tried and failed
    assert importlib.util.find_spec("triton").origin == str(tmp_path / "triton" / "__init__.py")


def test_rendering_without_a_gl_context_is_one_line():
    """MUJOCO_GL=glfw with no display (a desktop setting on a headless machine): the first render is one line
    saying which backends work headless, not MuJoCo's FatalError."""
    import os
    import subprocess

    code = ("import mujoco\n"
            "from slotmim_core.robots.rendering import Camera, RenderSettings, RobotError\n"
            "model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><camera name=\"eye\"/></worldbody></mujoco>')\n"
            "try:\n"
            "    Camera(model, mujoco.MjData(model), 'eye', RenderSettings(16, 16)).render()\n"
            "except RobotError as exc:\n"
            "    print(exc)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.run([sys.executable, "-c", code], env={**env, "MUJOCO_GL": "glfw"}, capture_output=True,
                          text=True, timeout=300)
    lines = proc.stdout.strip().splitlines()
    assert proc.returncode == 0 and len(lines) == 1, (proc.stdout, proc.stderr)
    assert lines[0].startswith("offscreen rendering failed with MUJOCO_GL=glfw (") and "MUJOCO_GL=egl" in lines[0]
