"""Test-session set-up that must happen before any test module imports a library."""

import os

# MuJoCo picks its OpenGL platform when first imported; headless rendering here is EGL
os.environ.setdefault("MUJOCO_GL", "egl")
