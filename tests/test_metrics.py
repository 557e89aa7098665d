"""Flock metrics on constructed cases, and heading conventions."""

import math

import numpy as np
import pytest
import torch

from compass_rl.language.headings import (MAX_COMMAND_CHARS, heading_to_velocity, lookup_command,
                                 velocity_to_heading, wrap_heading)
from compass_rl.evaluation.metrics import (Trajectory, com_heading_deg, flock_metrics, fragments,
                                heading_error_deg, largest_fragment_share, nn_cv,
                                velocity_variance)


def _lattice(n_side, spacing=2.0):
    xs, ys = np.meshgrid(np.arange(n_side) * spacing, np.arange(n_side) * spacing)
    return np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(float)


def test_two_separated_clusters_are_two_fragments():
    a = _lattice(3)
    b = _lattice(3) + 100.0
    assert fragments(np.concatenate([a, b]), r_c=4.0) == 2
    assert fragments(a, r_c=4.0) == 1
    assert fragments(a, r_c=1.0) == 9  # spacing 2 > r_c: all isolated


def test_largest_fragment_share_tells_a_straggler_from_a_split():
    flock = _lattice(7)  # 49 robots
    straggler = np.concatenate([flock, [[100.0, 100.0]]])
    halves = np.concatenate([_lattice(5), _lattice(5) + 100.0])
    assert fragments(straggler, r_c=4.0) == fragments(halves, r_c=4.0) == 2
    assert largest_fragment_share(straggler, r_c=4.0) == pytest.approx(49 / 50)
    assert largest_fragment_share(halves, r_c=4.0) == pytest.approx(0.5)
    assert largest_fragment_share(flock, r_c=4.0) == 1.0


def test_perfect_lattice_has_zero_cv_and_clumps_do_not():
    assert nn_cv(_lattice(5)) == pytest.approx(0.0, abs=1e-12)
    clumped = np.concatenate([_lattice(3, spacing=0.5), _lattice(3, spacing=3.0) + 20])
    assert nn_cv(clumped) > 0.5


@pytest.mark.parametrize("offset", [0.0, 3.0, -10.0, 45.0, 179.0])
def test_known_heading_offsets(offset):
    target = 350.0
    heading = (target + offset) % 360
    vel = heading_to_velocity(torch.full((20,), heading), torch.full((20,), 5.0)).numpy()
    traj = Trajectory(pos=np.tile(_lattice(2)[None], (20, 1, 1)),
                      vel=np.tile(vel[:, None, :], (1, 4, 1)),
                      target_heading=np.full(20, target), target_speed=np.full(20, 5.0), dt=0.1)
    m = flock_metrics(traj, settle_window=1.0)
    assert m["heading_error_deg"] == pytest.approx(abs(offset), abs=1e-3)
    assert m["mean_speed"] == pytest.approx(5.0)
    assert m["velocity_variance"] == pytest.approx(0.0, abs=1e-9)


def test_heading_error_formula_wraps():
    assert heading_error_deg(359.0, 1.0) == pytest.approx(2.0)
    assert heading_error_deg(90.0, 270.0) == pytest.approx(180.0)
    assert heading_error_deg(10.0, 350.0) == pytest.approx(20.0)


def test_velocity_variance_and_com_heading():
    vel = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 2.0], [0.0, 2.0]])
    assert velocity_variance(vel) == pytest.approx((2.0 + 2.0 + 1.0 + 1.0) / 4)  # mean (0, 1)
    assert com_heading_deg(vel) == pytest.approx(0.0)  # mean (0, 1): north


def test_stop_window_has_no_heading_error():
    traj = Trajectory(pos=np.tile(_lattice(2)[None], (5, 1, 1)), vel=np.zeros((5, 4, 2)),
                      target_heading=np.zeros(5), target_speed=np.zeros(5), dt=0.1)
    m = flock_metrics(traj, settle_window=0.2)
    assert m["heading_error_deg"] is None and m["mean_speed"] == 0.0


def test_aeronautical_convention():
    v = heading_to_velocity(torch.tensor([0.0, 90.0, 180.0, 270.0]), torch.tensor(2.0))
    torch.testing.assert_close(v, torch.tensor([[0.0, 2.0], [2.0, 0.0], [0.0, -2.0], [-2.0, 0.0]]),
                               atol=1e-6, rtol=0)
    torch.testing.assert_close(velocity_to_heading(v), torch.tensor([0.0, 90.0, 180.0, 270.0]))


@pytest.mark.parametrize("text, heading, speed", [
    ("go east", 90.0, 5.0), ("head North-East", 45.0, 5.0), ("go NE", 45.0, 5.0),
    ("navigate North-northeast", 22.5, 5.0), ("toward three o'clock", 90.0, 5.0),
    ("fly toward twelve o'clock", 0.0, 5.0), ("travel 135.5", 135.5, 5.0),
    ("stop.", None, 0.0), ("Hold position", None, 0.0), ("steer south west", 225.0, 5.0),
    ("the opposite of south", 0.0, 5.0), ("away from the West", 90.0, 5.0),
])
def test_lookup_command(text, heading, speed):
    assert lookup_command(text) == (heading, speed)


@pytest.mark.parametrize("text, why", [
    ("do not go north, go south", "a negation: not"),
    ("never stop, keep going east", "a negation: never"),
    ("don't head west", "a negation: don't"),
    ("go north, then south", "different directions: north, south"),
    ("head NE or SW", "different directions: NE, SW"),
    ("east toward nine o'clock", "different directions: east, nine o'clock"),
    ("stop, then go east", "a move and a stop: east, go and stop"),
    ("hold a bearing of 90", "a move and a stop: 90 and hold"),
])
def test_ambiguous_command_is_refused_not_guessed(text, why):
    with pytest.raises(ValueError) as err:
        lookup_command(text)
    message = str(err.value)
    assert f"is ambiguous ({why}): give heading=<degrees>" in message and "\n" not in message


def test_one_direction_said_twice_is_not_ambiguous():
    assert lookup_command("go east (E)") == (90.0, 5.0)
    assert lookup_command("head north-east, NE") == (45.0, 5.0)


def test_long_command_is_refused_without_echoing_it():
    assert lookup_command("go north" + " " * (MAX_COMMAND_CHARS - 8)) == (0.0, 5.0)
    text = "go north " * 11_000  # ~100 kB
    with pytest.raises(ValueError, match=f"capped at {MAX_COMMAND_CHARS}") as err:
        lookup_command(text)
    assert len(str(err.value)) < 300 and "\n" not in str(err.value)


@pytest.mark.parametrize("heading, wrapped", [
    (400.0, 40.0), (-90.0, 270.0), (360.0, 0.0), (720.0, 0.0), (-1e-20, 0.0), (359.5, 359.5),
])
def test_headings_wrap_into_0_360(heading, wrapped):
    assert wrap_heading(heading) == wrapped
    assert 0.0 <= wrap_heading(heading) < 360.0


def test_numeric_bearing_is_read_in_0_360():
    assert lookup_command("head 400") == (40.0, 5.0)
    assert lookup_command("bearing -90") == (270.0, 5.0)


def test_metrics_on_real_expert_flight_match_settled_state():
    from compass_rl.config import EnvConfig, ExpertConfig
    from compass_rl.envs import make_env
    from compass_rl.envs.builders import make_schedule
    from compass_rl.evaluation.flight import fly, make_expert

    cfg = EnvConfig(n_agents=16, batch_size=2)
    env = make_env(config=cfg, schedule=make_schedule(command="go north"))
    ro = fly(env, make_expert(config=ExpertConfig(), env_config=cfg), duration=20)
    traj = Trajectory.from_rollout(ro, dt=cfg.dt, fleet=1)
    assert traj.pos.shape == (201, 16, 2)
    assert math.isclose(traj.times[-1], 20.0)
    m = flock_metrics(traj, settle_window=5)
    assert m["target_heading"] == 0.0 and m["heading_error_deg"] < 0.5


def test_crowding_response_scores_the_answer_to_crowding():
    from compass_rl.config import ExpertConfig
    from compass_rl.evaluation.diagnostics import crowding_response
    from compass_rl.expert import CentralizedExpert

    expert = CentralizedExpert(config=ExpertConfig(), a_max=5.0)
    same = crowding_response(expert, expert, spacings=(1.0, 2.0))
    assert [r["spacing"] for r in same] == [1.0, 2.0]
    for row in same:
        assert row["expert_norm"] > 0.5 and row["ratio"] == pytest.approx(1.0)
        assert row["cosine"] == pytest.approx(1.0)
    assert same[0]["expert_norm"] > same[1]["expert_norm"]  # denser pushes harder
    # a policy blind to positions (alignment and tracking only) answers nothing at cruise
    blind = CentralizedExpert(config=ExpertConfig(k_cohesion=0.0, k_repulsion=0.0), a_max=5.0)
    assert all(r["policy_norm"] < 1e-5 for r in crowding_response(blind, expert))
    with pytest.raises(ValueError, match="spacing=0.0"):
        crowding_response(expert, expert, spacings=(0.0,))


def test_training_curves_read_the_newest_value_of_each_logged_step(tmp_path):
    from compass_rl.evaluation.plots import read_scalars, save_figure, training_curves

    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "loss.csv").write_text("3,2.0\n6,1.5\n6,1.25\n9,1.")  # resumed; cut
    series = read_scalars(tmp_path)
    assert series == {"train/loss": [(3.0, 2.0), (6.0, 1.25), (9.0, 1.0)]}
    assert save_figure(training_curves(series), tmp_path / "c.png").stat().st_size > 5_000


def test_intervals_cover_the_figure_and_narrow_with_more_flights():
    from compass_rl.evaluation import confidence

    rng = np.random.default_rng(1)
    few, many = rng.exponential(3.0, 24), rng.exponential(3.0, 384)
    for errors in (few, many):
        lo, hi = confidence.median_interval(errors)
        assert lo < np.median(errors) < hi
    assert np.diff(confidence.median_interval(many)) < np.diff(confidence.median_interval(few))
    assert confidence.median_interval(few) == confidence.median_interval(few)  # seeded
    # Wilson: 29 of 96 misread (the demo's loop) lies within 22-40 %
    assert np.allclose(confidence.share_interval(29, 96), [0.219, 0.400], atol=1e-3)
    assert confidence.share_interval(0, 96)[0] == 0.0
    got = confidence.flight_intervals([1.0, 2.0, 30.0], misread_deg=10.0)
    assert got["misread_ci95"][0] < 1 / 3 < got["misread_ci95"][1]
    assert confidence.flight_intervals([], misread_deg=10.0) == {}


def test_paired_comparison_tells_a_real_difference_from_noise_and_refuses_other_flights():
    from compass_rl.evaluation import confidence

    def flights(errors, prompts=None):
        return [{"prompt": p, "target_speed": 5.0, "heading_error_deg": float(e)}
                for p, e in zip(prompts or [f"p{i}" for i in range(len(errors))], errors)]

    rng = np.random.default_rng(0)
    base = rng.exponential(4.0, 96)
    same = confidence.paired_comparison(flights(base + rng.normal(0, 0.1, 96)),
                                        flights(base), misread_deg=10.0)
    better = confidence.paired_comparison(flights(base * 0.3), flights(base), misread_deg=10.0)
    assert same["wilcoxon_p"] > 0.01 and same["mcnemar_p"] > 0.05
    assert better["wilcoxon_p"] < 1e-6 and better["median_error_difference_deg"] < 0
    assert better["misread_only_a"] == 0 and better["misread_only_b"] == int((base > 10).sum())
    with pytest.raises(ValueError, match="different test flights"):
        confidence.paired_comparison(flights(base[:3], ["a", "b", "c"]),
                                     flights(base[:3], ["a", "b", "d"]), misread_deg=10.0)
