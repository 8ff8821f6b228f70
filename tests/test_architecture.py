"""The layers hold: the dm_env world imports without torch (lint-imports checks the rest, in CI)."""

import subprocess
import sys


def test_the_dm_env_world_imports_no_torch_in_a_fresh_interpreter():
    code = ("import sys, guidedog, guidedog.envs, guidedog.envs.task, guidedog.envs.layout, guidedog.envs.gym, "
            "guidedog.envs.simulator, guidedog.config; env = guidedog.envs.load('simple', seed=0); env.reset(); "
            "print(sorted(m for m in ('torch', 'torchrl', 'tensordict') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
