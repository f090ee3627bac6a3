"""Safety-Gym-style navigation on MuJoCo: batched envs, named tasks, rendering.

Modules: :mod:`.config` (task settings), :mod:`.robots` (point, car), :mod:`.world` (MJCF
built once per env), :mod:`.layout` (keepout sampler), :mod:`.lidar` (pseudo-lidar),
:mod:`.tasks` (reward and cost), :mod:`.env` (the batched ``EnvBase``), :mod:`.suite` (named
tasks), :mod:`.render` (matplotlib layouts and MuJoCo frames).
"""

from torchrl_safe.envs.navigation.config import NavConfig
from torchrl_safe.envs.navigation.env import NavigationEnv
from torchrl_safe.envs.navigation import suite  # noqa: F401  (registers the named tasks)
from torchrl_safe.envs.navigation.suite import TASKS

__all__ = ["NavConfig", "NavigationEnv", "TASKS"]
