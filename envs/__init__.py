"""TorchRL environments of compass_rl (installed as ``compass_rl.envs``)."""

from compass_rl.envs.flocking import LanguageFlockingEnv
from compass_rl.envs.builders import make_env

__all__ = ["LanguageFlockingEnv", "make_env"]
