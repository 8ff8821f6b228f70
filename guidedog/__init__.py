"""guidedog: a robot guide dog learning to walk mazes, built on MuJoCo, dm_control and TorchRL.

Importing ``guidedog`` (or the dm_env world in ``guidedog.envs``) imports no torch: the layers that need it load
it themselves.
"""

import os
import sys

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless: render offscreen (EGL) instead of failing on GLFW

__version__ = "0.1.0"
