"""The native env: dynamics, initial state, specs, commands, collectors, bad input."""

import math

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from compass_rl import keys
from compass_rl.config import Command, CommandSchedule, EnvConfig
from compass_rl.envs import LanguageFlockingEnv, make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.envs.dynamics import clip_norm, local_observation
from compass_rl.language.headings import lookup_command
from tests.conftest import build_env, expert_for


def test_check_env_specs(small_env):
    check_env_specs(small_env)


@pytest.mark.parametrize("mode", ["dense", "sparse"])
def test_specs_both_neighbor_modes(mode):
    check_env_specs(build_env(n_agents=12, batch_size=3, neighbor_mode=mode))


def test_double_integrator_against_hand_computed_steps():
    env = build_env(n_agents=2, batch_size=1, dt=0.1, a_max=5.0)
    td = env.reset()
    p0, v0 = td[keys.POSITION].clone(), td[keys.VELOCITY].clone()
    u = torch.tensor([[[1.0, -2.0], [6.0, 8.0]]])  # second robot: |u| = 10 > a_max -> (3, 4)
    td.set(keys.ACTION, u)
    nxt = env.step(td)["next"]
    u_clipped = torch.tensor([[[1.0, -2.0], [3.0, 4.0]]])
    v1 = v0 + u_clipped * 0.1
    p1 = p0 + v1 * 0.1  # semi-implicit: the new velocity moves the robot
    torch.testing.assert_close(nxt[keys.VELOCITY], v1)
    torch.testing.assert_close(nxt[keys.POSITION], p1)
    # a second step from there, by hand
    nxt.set(keys.ACTION, torch.zeros(1, 2, 2))
    nxt2 = env.step(nxt)["next"]
    torch.testing.assert_close(nxt2[keys.POSITION], p1 + v1 * 0.1)
    assert nxt2[keys.TIME].item() == pytest.approx(0.2)


def test_clip_norm_keeps_direction():
    u = torch.tensor([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    out = clip_norm(u, 1.0)
    torch.testing.assert_close(out, torch.tensor([[0.6, 0.8], [0.3, 0.4], [0.0, 0.0]]))


def test_initial_state_density_and_velocities():
    n = 4096
    env = build_env(n_agents=n, batch_size=1)
    td = env.reset()
    pos, vel = td[keys.POSITION][0], td[keys.VELOCITY][0]
    radius = math.sqrt(4 * n / math.pi)
    r = pos.norm(dim=-1)
    assert r.max() <= radius + 1e-4
    # uniform on the disk: the fraction inside radius/sqrt(2) is one half, density 0.25
    assert (r <= radius / math.sqrt(2)).float().mean().item() == pytest.approx(0.5, abs=0.03)
    inner = (r <= radius / 2).sum().item() / (math.pi * (radius / 2) ** 2)
    assert inner == pytest.approx(0.25, rel=0.1)
    assert vel.abs().max() <= 5.0 and vel.abs().max() > 4.9
    assert vel.mean().abs() < 0.2


def test_seeded_per_fleet_and_reproducible():
    a = build_env(n_agents=8, batch_size=3, seed=7).reset()
    b = build_env(n_agents=8, batch_size=3, seed=7).reset()
    torch.testing.assert_close(a[keys.POSITION], b[keys.POSITION])
    # fleet b's draws do not depend on how many fleets run beside it
    single = build_env(n_agents=8, batch_size=1, seed=7).reset()
    torch.testing.assert_close(single[keys.POSITION][0], a[keys.POSITION][0])
    assert not torch.allclose(a[keys.POSITION][0], a[keys.POSITION][1])
    c = build_env(n_agents=8, batch_size=3, seed=8).reset()
    assert not torch.allclose(a[keys.POSITION], c[keys.POSITION])


def test_next_episode_differs_and_set_seed_restarts():
    env = build_env(n_agents=8, batch_size=1, seed=3)
    first = env.reset()[keys.POSITION].clone()
    second = env.reset()[keys.POSITION].clone()
    assert not torch.allclose(first, second)
    env.set_seed(3)
    torch.testing.assert_close(env.reset()[keys.POSITION], first)


def test_partial_reset_only_touches_masked_fleets():
    env = build_env(n_agents=8, batch_size=2)
    td = env.reset()
    td.set(keys.ACTION, torch.ones(2, 8, 2))
    nxt = env.step(td)["next"]
    nxt.set("_reset", torch.tensor([[True], [False]]))
    out = env.reset(nxt)
    torch.testing.assert_close(out[keys.POSITION][1], nxt[keys.POSITION][1])
    assert out[keys.TIME][0].item() == 0 and out[keys.TIME][1].item() == pytest.approx(0.1)


def test_heading_convention_in_targets():
    td = build_env(n_agents=4, batch_size=1, command="go east").reset()
    assert td[keys.TARGET_HEADING].unique().item() == 90.0
    assert td[keys.TARGET_SPEED].unique().item() == 5.0


def test_command_schedule_switches_to_stop():
    schedule = make_schedule(command="go east", switch_to="stop", switch_at=0.3)
    env = make_env(config=EnvConfig(n_agents=4, batch_size=1), schedule=schedule)
    ro = env.rollout(5, expert_for(env))
    speeds = ro["next", *keys.TARGET_SPEED][0, :, 0, 0].tolist()
    assert speeds == [5.0, 5.0, 0.0, 0.0, 0.0]  # states at 0.1 .. 0.5 s


def test_per_robot_prompt_index_is_tiled():
    cmd = Command.from_text("go north", prompt_index=(3, 4))
    env = make_env(config=EnvConfig(n_agents=5, batch_size=2),
                   schedule=CommandSchedule.constant(cmd))
    assert env.reset()[keys.PROMPT_INDEX][0].tolist() == [3, 4, 3, 4, 3]


def test_observation_uses_neighbours_only():
    pos = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [20.0, 0.0]]])
    vel = torch.tensor([[[1.0, 0.0], [3.0, 0.0], [100.0, 100.0]]])
    obs = local_observation(pos, vel, r_c=4.0, sparse=False)
    torch.testing.assert_close(obs[0, 0], torch.tensor([1.0, 0.0, 3.0, -2.0, 0.0]))
    torch.testing.assert_close(obs[0, 1], torch.tensor([3.0, 0.0, 3.0, 2.0, 0.0]))
    # isolated robot: mean distance = r_c, no velocity error
    torch.testing.assert_close(obs[0, 2], torch.tensor([100.0, 100.0, 4.0, 0.0, 0.0]))


@pytest.mark.parametrize("n_agents", [7, 300])
def test_dense_and_sparse_observations_agree(n_agents):
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(3, n_agents, 2, generator=g) * math.sqrt(4 * n_agents / math.pi)
    vel = torch.randn(3, n_agents, 2, generator=g)
    dense = local_observation(pos, vel, r_c=4.0, sparse=False)
    sparse = local_observation(pos, vel, r_c=4.0, sparse=True)
    torch.testing.assert_close(dense, sparse, atol=1e-5, rtol=1e-5)


def test_zero_radius_means_no_neighbours():
    env = build_env(n_agents=6, batch_size=1, r_c=0.0, neighbor_mode="sparse")
    obs = env.reset()[keys.OBSERVATION]
    assert (obs[..., 2] == 0).all() and (obs[..., 3:] == 0).all()


def test_collector_runs_with_expert(small_env):
    collector = Collector(small_env, expert_for(small_env), frames_per_batch=20, total_frames=40,
                          auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[0]
    assert batch[keys.ACTION].shape[-2:] == (16, 2)
    assert torch.isfinite(batch["next", *keys.REWARD]).all()


def test_truncation_at_max_steps():
    env = build_env(n_agents=4, batch_size=2, max_steps=3)
    ro = env.rollout(10, expert_for(env))
    assert ro.shape == (2, 3)
    assert ro["next", "truncated"][:, -1].all()


@pytest.mark.parametrize("field, value, match", [
    ("n_agents", 0, "n_agents=0 is invalid: n_agents must be an integer >= 1"),
    ("n_agents", -3, "n_agents=-3"),
    ("r_c", -1.0, "r_c=-1.0 is invalid: r_c must be a finite number >= 0"),
    ("dt", 0.0, "dt=0.0 is invalid: dt must be a finite number > 0"),
    ("a_max", 0.0, "a_max=0.0 is invalid: a_max must be a finite number > 0"),
    ("a_max", float("inf"), "a_max=inf"),
    ("neighbor_mode", "kd", "neighbor_mode='kd'"),
])
def test_bad_config_is_one_line_error(field, value, match):
    with pytest.raises(ValueError, match=match) as err:
        EnvConfig(**{field: value})
    assert "\n" not in str(err.value)


def test_unknown_command_without_heading():
    with pytest.raises(ValueError, match="pass heading=<degrees>") as err:
        make_schedule(command="do a barrel roll")
    assert "\n" not in str(err.value)
    assert make_schedule(command="do a barrel roll", heading=33.0).commands[0].heading == 33.0


def test_schedule_headings_are_wrapped_into_0_360():
    schedule = make_schedule(command="do a barrel roll", heading=400, switch_to="head for the hills",
                             switch_at=1.0, switch_heading=-90.0)
    assert [c.heading for c in schedule.commands] == [40.0, 270.0]
    assert Command(text="go", heading=720.0).heading == 0.0
    env = make_env(config=EnvConfig(n_agents=3), schedule=schedule)
    assert env.reset()["agents", "target_heading"].unique().tolist() == [40.0]


def test_ambiguous_or_long_command_needs_a_heading():
    with pytest.raises(ValueError, match="is ambiguous .*: give heading=<degrees>"):
        make_schedule(command="do not go north")
    with pytest.raises(ValueError, match="is ambiguous"):
        make_schedule(command="go east", switch_to="never stop", switch_at=1.0)
    assert make_schedule(command="do not go north", heading=180.0).commands[0].heading == 180.0
    with pytest.raises(ValueError, match="capped at 200"):
        make_schedule(command="x" * 100_000, heading=0.0)  # a heading does not lift the cap


@pytest.mark.parametrize("text, why", [
    ("go 90 then 270", "different directions: 90, 270"),
    ("go east, bearing 270", "different directions: east, 270"),
    ("toward three o'clock or 200", "different directions: three o'clock, 200"),
])
def test_two_bearings_or_a_bearing_against_a_word_are_refused(text, why):
    with pytest.raises(ValueError, match=f"is ambiguous \\({why}\\)"):
        lookup_command(text)


@pytest.mark.parametrize("text, heading", [
    ("go east, bearing 90", 90.0), ("travel 135.5", 135.5), ("head 270 degrees", 270.0),
    ("go north at 5 m/s", 0.0), ("toward 3 o'clock", 90.0), ("fly -45", 315.0),
])
def test_a_bearing_that_agrees_or_a_number_that_is_not_one_is_read(text, heading):
    assert lookup_command(text) == (heading, 5.0)


def test_nan_action_names_the_robots(small_env):
    td = small_env.reset()
    u = torch.zeros(2, 16, 2)
    u[1, 5, 0] = float("nan")
    u[0, 2, 1] = float("inf")
    td.set(keys.ACTION, u)
    with pytest.raises(ValueError, match=r"\(fleet, robot\) \[\[0, 2\], \[1, 5\]\]"):
        small_env.step(td)


def test_wrong_types_rejected():
    with pytest.raises(TypeError, match="EnvConfig"):
        LanguageFlockingEnv(config={"n_agents": 3}, schedule=make_schedule(command="go east"))


def test_per_fleet_schedules_command_each_fleet_its_own_prompt():
    from compass_rl.config import Command, CommandSchedule, EnvConfig
    from compass_rl.envs import make_env

    east = CommandSchedule.constant(Command.from_text("go east"))
    stop = CommandSchedule.constant(Command.from_text("stop"))
    env = make_env(config=EnvConfig(n_agents=4, batch_size=2), schedule=[east, stop])
    td = env.reset()
    assert td["agents", "target_heading"][:, 0, 0].tolist() == [90.0, 0.0]
    assert td["agents", "target_speed"][:, 0, 0].tolist() == [5.0, 0.0]
    assert td["agents", "prompt_index"][1].eq(Command.from_text("stop").prompt_index).all()
    env.set_schedule(stop)  # one schedule for every fleet again
    assert env.reset()["agents", "target_speed"].eq(0).all()
    with pytest.raises(TypeError, match="one per fleet"):
        env.set_schedule([east])


def test_group_map_names_every_robot_of_the_agents_group(small_env):
    group_map = small_env.group_map
    assert list(group_map) == ["agents"] and len(group_map["agents"]) == small_env.n_agents
    # the group's entries are stacked over exactly those robots
    assert small_env.observation_spec["agents"].shape[-1] == len(group_map["agents"])
