"""Shared fixtures: small envs and the expert."""

import pytest
import torch

from compass_rl.config import EnvConfig, ExpertConfig
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.flight import make_expert


def build_env(n_agents=16, batch_size=2, command="go east", **kwargs):
    """A native env with one command; extra kwargs go to EnvConfig."""
    return make_env(config=EnvConfig(n_agents=n_agents, batch_size=batch_size, **kwargs),
                    schedule=make_schedule(command=command))


@pytest.fixture
def small_env():
    return build_env()


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(2)


def expert_for(env):
    return make_expert(config=ExpertConfig(), env_config=env.config)
