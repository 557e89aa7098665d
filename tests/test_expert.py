"""The centralised expert: a TensorDict policy and relabeller that flocks as specified."""

import numpy as np
import pytest
import torch

from compass_rl import keys
from compass_rl.config import EnvConfig, ExpertConfig
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.expert import EXPERTS, CentralizedExpert, expert_acceleration
from compass_rl.evaluation.flight import fly, make_expert
from compass_rl.evaluation.metrics import Trajectory, flock_metrics
from tests.conftest import build_env


#: The neighbour-only expert the recipe's default labels with.
LOCAL = EXPERTS["neighbour"]


def _flight(n_agents, *, stop_at=None, duration=60.0, seed=0, expert=ExpertConfig()):
    schedule = make_schedule(command="go east", switch_to="stop" if stop_at else None,
                             switch_at=stop_at)
    cfg = EnvConfig(n_agents=n_agents, batch_size=1, seed=seed)
    env = make_env(config=cfg, schedule=schedule)
    rollout = fly(env, make_expert(config=expert, env_config=cfg), duration=duration)
    return Trajectory.from_rollout(rollout, dt=cfg.dt)


def _check_flocking(n_agents, seed=0, expert=ExpertConfig()):
    traj = _flight(n_agents, seed=seed, expert=expert)
    m = flock_metrics(traj)
    assert m["fragments_max"] == 1
    assert abs(m["mean_speed"] - 5.0) <= 0.1
    assert m["heading_error_deg"] < 0.5
    stop = _flight(n_agents, stop_at=15.0, duration=40.0, seed=seed, expert=expert)
    speed = np.linalg.norm(stop.vel, axis=-1).mean(axis=-1)
    after = speed[int(round(35.0 / stop.dt)):]  # from 20 s after the switch on
    assert after.max() < 0.05
    assert flock_metrics(stop)["fragments_max"] == 1


@pytest.mark.parametrize("seed", [0, 1])
def test_expert_flocks_at_64(seed):
    _check_flocking(64, seed=seed)


@pytest.mark.parametrize("seed", [0, 1])
def test_neighbour_only_expert_flocks_at_64(seed):
    _check_flocking(64, seed=seed, expert=LOCAL)


@pytest.mark.slow
@pytest.mark.parametrize("n_agents", [8, 16, 32, 128, 256, 512, 1024])
def test_expert_flocks_at_every_scale(n_agents):
    _check_flocking(n_agents)


def test_internal_terms_do_not_move_the_centre_of_mass():
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(2, 40, 2, generator=g) * 10
    vel = torch.randn(2, 40, 2, generator=g)
    target = torch.zeros(2, 40, 2)
    cfg = ExpertConfig(k_track=0.0)
    u = expert_acceleration(pos, vel, target, config=cfg, a_max=1e6, sparse=False)
    torch.testing.assert_close(u.sum(dim=1), torch.zeros(2, 2), atol=1e-4, rtol=0)


@pytest.mark.parametrize("cohesion_radius, local_radius", [(0.0, 0.0), (4.0, 0.0), (0.0, 4.0)])
def test_dense_and_sparse_expert_agree(cohesion_radius, local_radius):
    g = torch.Generator().manual_seed(1)
    pos = torch.rand(2, 300, 2, generator=g) * 60  # sparse enough for isolated robots
    vel = torch.randn(2, 300, 2, generator=g)
    target = torch.ones(2, 300, 2)
    cfg = ExpertConfig(cohesion_radius=cohesion_radius, local_radius=local_radius)
    a = expert_acceleration(pos, vel, target, config=cfg, a_max=5.0, sparse=False)
    b = expert_acceleration(pos, vel, target, config=cfg, a_max=5.0, sparse=True)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_repulsion_is_smooth_at_cutoff():
    cfg = ExpertConfig(k_align=0, k_track=0, k_cohesion=0)
    zeros = torch.zeros(1, 2, 2)
    for d, expect_zero in ((cfg.d_repulsion + 1e-3, True), (cfg.d_repulsion - 1e-3, False)):
        pos = torch.tensor([[[0.0, 0.0], [d, 0.0]]])
        u = expert_acceleration(pos, zeros, zeros, config=cfg, a_max=10.0, sparse=False)
        assert (u.abs().max() == 0) == expect_zero
        assert u.abs().max() < 1e-5  # no jump at the cut-off


def test_cohesion_radius_spares_isolated_robots_only():
    # three robots in a row 0.5 m apart and one 50 m away, all at rest and at the target
    pos = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [50.0, 0.0]]])
    zeros = torch.zeros(1, 4, 2)
    cfg = dict(k_align=0.0, k_track=0.0, k_repulsion=0.0)
    every = expert_acceleration(pos, zeros, zeros, config=ExpertConfig(**cfg), a_max=1e6,
                                sparse=False)
    near = expert_acceleration(pos, zeros, zeros, a_max=1e6, sparse=False,
                               config=ExpertConfig(**cfg, cohesion_radius=4.0))
    assert every[0, 3].norm() > 0 and near[0, 3].norm() == 0  # the isolated robot
    torch.testing.assert_close(near[0, :3], every[0, :3])  # the others keep their pull


def test_local_radius_uses_neighbourhood_means():
    # robots 0-2 in a row 1 m apart, robot 3 alone 50 m away; only alignment and cohesion
    pos = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [50.0, 0.0]]])
    vel = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [3.0, 3.0]]])
    zeros = torch.zeros(1, 4, 2)
    cfg = ExpertConfig(k_align=1.0, k_track=0.0, k_cohesion=1.0, k_repulsion=0.0,
                       local_radius=1.5)
    u = expert_acceleration(pos, vel, zeros, config=cfg, a_max=1e6, sparse=False)
    rim = 1 / np.sqrt(4 / (np.pi * cfg.density))  # cohesion gain k_c / R
    # robot 0 sees robot 1 only; robot 1 sees 0 and 2 (centred, so no pull)
    torch.testing.assert_close(u[0, 0], (vel[0, 1] - vel[0, 0]) + rim * (pos[0, 1] - pos[0, 0]))
    torch.testing.assert_close(u[0, 1], (vel[0, [0, 2]].mean(0) - vel[0, 1]))
    assert u[0, 3].norm() == 0  # alone: neither term, whatever its velocity
    fleet = expert_acceleration(pos, vel, zeros, config=ExpertConfig(
        k_align=1.0, k_track=0.0, k_cohesion=1.0, k_repulsion=0.0), a_max=1e6, sparse=False)
    assert fleet[0, 3].norm() > 1  # the paper's expert pulls it with the fleet's means


def test_relabeller_writes_expert_action_only():
    env = build_env(n_agents=8, batch_size=2)
    td = env.reset()
    td.set(keys.ACTION, torch.zeros(2, 8, 2))
    relabel = make_expert(config=ExpertConfig(), env_config=env.config, relabel=True)
    out = relabel(td)
    assert (out[keys.ACTION] == 0).all()
    assert out[keys.EXPERT_ACTION].shape == (2, 8, 2)
    assert out[keys.EXPERT_ACTION].norm(dim=-1).max() <= env.config.a_max + 1e-5
    flyer = CentralizedExpert(config=ExpertConfig(), a_max=env.config.a_max)
    torch.testing.assert_close(flyer(td.clone())[keys.ACTION], out[keys.EXPERT_ACTION])


@pytest.mark.parametrize("kwargs, match", [
    ({"k_align": -1.0}, "k_align=-1.0 is invalid"),
    ({"d_repulsion": 0.0}, "d_repulsion=0.0 is invalid"),
    ({"cohesion_radius": -1.0}, "cohesion_radius=-1.0 is invalid"),
    ({"local_radius": float("nan")}, "local_radius=nan is invalid"),
])
def test_bad_gains(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ExpertConfig(**kwargs)


def test_bad_a_max():
    with pytest.raises(ValueError, match="a_max=0.0 is invalid"):
        CentralizedExpert(config=ExpertConfig(), a_max=0.0)
