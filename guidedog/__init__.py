"""guidedog: a robot guide dog learning to walk mazes, built on MuJoCo, dm_control and TorchRL."""

import os
import sys
import warnings

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless: render offscreen (EGL) instead of failing on GLFW

# TorchRL 0.15 announces, at import, deprecations inside its own collectors: noise to our users. Its import
# also puts a 'once' filter for its own DeprecationWarnings at the front of the list, ahead of any filter we set
# before it, so import it here under our filter and keep the filters it added.
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=r"Creating \w*WeightUpdater", category=DeprecationWarning)
    before = list(warnings.filters)
    import torchrl.collectors  # noqa: F401, E402

    added = [f for f in warnings.filters if f not in before]
warnings.filters[:0] = added
getattr(warnings, "_filters_mutated", lambda: None)()  # drop cached decisions made under the old list
del before, added

__version__ = "0.1.0"
