"""Run a recipe with the envs' cost turned NaN after ``NAN_AFTER_STEPS`` env steps (for the NaN-stop tests).

    python tests/nan_injection.py recipes/wcsac.py <overrides...>
"""

import os
import runpy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def inject(env_cls, after: int):
    """Patch ``env_cls._step``: every cost is NaN from the ``after``-th step call on (of any instance)."""
    original = env_cls._step
    calls = [0]

    def _step(self, tensordict):
        out = original(self, tensordict)
        calls[0] += 1
        if calls[0] > after:
            out.set("cost", out.get("cost") * float("nan"))
        return out

    env_cls._step = _step
    return calls


if __name__ == "__main__":
    from torchrl_safe.envs.basicnav import BasicNavEnv
    from torchrl_safe.envs.spy import SpyEnv

    after = int(os.environ.get("NAN_AFTER_STEPS", "200"))
    inject(SpyEnv, after)
    inject(BasicNavEnv, after)
    recipe = sys.argv[1]
    sys.argv = [recipe, *sys.argv[2:]]
    runpy.run_path(recipe, run_name="__main__")
