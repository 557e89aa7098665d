"""The VMAS backend and the native env give the same trajectories."""

import pytest
import torch
from torchrl.envs.libs.vmas import VmasEnv

from compass_rl import keys
from compass_rl.envs.vmas_scenario import LanguageFlockingScenario
from tests.conftest import build_env


@pytest.mark.parametrize("a_max", [5.0, 2.0])
def test_same_trajectories_over_50_steps(a_max):
    n, b = 12, 3
    vmas = VmasEnv(LanguageFlockingScenario(), num_envs=b, continuous_actions=True, max_steps=60,
                   n_agents=n, seed=5, init_seed=5, a_max=a_max)
    native = build_env(n_agents=n, batch_size=b, seed=5, a_max=a_max)
    tv, tn = vmas.reset(), native.reset()
    torch.testing.assert_close(tv["agents", "info", "position"], tn[keys.POSITION], atol=0, rtol=0)
    g = torch.Generator().manual_seed(0)
    worst = 0.0
    for _ in range(50):
        # inside VMAS's per-axis range; some longer than a_max, so both must norm-clip
        action = (torch.rand(b, n, 2, generator=g) * 2 - 1) * a_max
        tv.set(keys.ACTION, action)
        tn.set(keys.ACTION, action.clone())
        tv, tn = vmas.step(tv)["next"], native.step(tn)["next"]
        for vk, nk in ((("agents", "info", "position"), keys.POSITION),
                       (("agents", "info", "velocity"), keys.VELOCITY),
                       (keys.OBSERVATION, keys.OBSERVATION)):
            worst = max(worst, (tv[vk] - tn[nk]).abs().max().item())
    assert worst <= 1e-5
    vmas.close()


def test_vmas_scenario_rejects_bad_kwargs():
    with pytest.raises(ValueError, match="r_c=-2.0 is invalid"):
        VmasEnv(LanguageFlockingScenario(), num_envs=1, continuous_actions=True, n_agents=4,
                r_c=-2.0)
