"""The reading's confidence and the gate that holds a fleet whose command was not understood."""

import dataclasses
import json
import math

import pytest
import torch
from tensordict import TensorDict

from compass_rl import keys
from compass_rl.config import FeedbackConfig, ModelConfig, ReaderConfig
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.config import EnvConfig
from compass_rl.evaluation.flight import fly, reading_metrics, set_gate
from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.language.traces import SamplingConfig, TraceStore
from compass_rl.modules import CommandReader
from compass_rl.modules.gate import (REC_GATE_PENDING, REC_GATE_PROMPT, REC_HELD, GateStep,
                                     group_mean)
from compass_rl.modules.registry import backbone_config
from compass_rl.policies import PolicySpec, build_policy, load_programs

REASONING = "reasoning_step"


def test_group_mean_averages_within_each_fleet_and_group():
    values = torch.tensor([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    groups = torch.tensor([[0, 1, 0, 1], [0, 0, 0, 2]])
    assert group_mean(values, groups).tolist() == [[2.0, 3.0, 2.0, 3.0], [6.0, 6.0, 6.0, 8.0]]


def _reader_with_weights(weights: torch.Tensor) -> tuple[CommandReader, torch.Tensor]:
    """An anchor reader whose scores are ``log weights`` for z = the identity's rows."""
    k = weights.shape[-1] - 1
    reader = CommandReader(embedding_dim=weights.shape[-1], hidden=4, anchors=k)
    reader.net = torch.nn.Sequential(torch.nn.Identity())
    return reader, weights.clamp_min(1e-12).log()


def test_confidence_is_one_on_an_anchor_or_between_neighbours_and_falls_as_it_spreads():
    k = 16
    w = torch.zeros(5, k + 1)
    w[0, 4] = 1.0                       # east
    w[1, 4] = w[1, 5] = 0.5             # between east and its neighbour, 22.5 deg apart
    w[2, 4] = w[2, 12] = 0.5            # east and west: no direction
    w[3, k] = 1.0                       # stop
    w[4, 4] = w[4, k] = 0.5             # east or stop
    reader, z = _reader_with_weights(w)
    c = reader.confidence(z)
    assert c[0] == pytest.approx(1.0, abs=1e-5) and c[3] == pytest.approx(1.0, abs=1e-5)
    assert c[1] == pytest.approx(math.cos(math.radians(11.25)), abs=1e-4)
    assert c[2] == pytest.approx(0.0, abs=1e-4) and c[4] == pytest.approx(0.5, abs=1e-4)


def _gate_td(conf, prompt, reasoning, state=None):
    b, n = conf.shape
    td = TensorDict({keys.CONFIDENCE: conf[..., None], keys.PROMPT_INDEX: prompt,
                     keys.VELOCITY: torch.ones(b, n, 2), keys.ACTION: torch.zeros(b, n, 2),
                     REASONING: reasoning}, batch_size=[b])
    if state is not None:
        for key in (REC_GATE_PROMPT, REC_GATE_PENDING, REC_HELD):
            td.set(key, state.get(key))
    return td


def test_the_gate_decides_at_a_commands_first_reasoning_step_and_holds_until_it_changes():
    gate = GateStep(0.9, dt=0.1, reasoning_key=REASONING)
    yes = torch.tensor([True, True])
    # two fleets of 3: fleet 0 reads prompt 1 (doubtful), fleet 1 prompt 2 (sure)
    conf = torch.tensor([[0.5, 0.5, 0.5], [0.95, 0.99, 0.97]])
    prompt = torch.tensor([[1, 1, 1], [2, 2, 2]])
    td = gate(_gate_td(conf, prompt, yes))
    assert td[keys.HELD][..., 0].tolist() == [[True] * 3, [False] * 3]
    assert td[keys.ACTION][0].tolist() == [[-10.0, -10.0]] * 3  # brake: -v / dt
    assert td[keys.ACTION][1].abs().sum() == 0  # the policy's own action
    # the decision holds while the command stays, even if a later reading is surer
    td = gate(_gate_td(torch.ones(2, 3), prompt, yes, td))
    assert td[keys.HELD][0, :, 0].all()
    # robot 0 of fleet 0 gets a new command between reasoning steps: decided at the next one
    prompt2 = torch.tensor([[3, 1, 1], [2, 2, 2]])
    td = gate(_gate_td(torch.ones(2, 3), prompt2, torch.tensor([False, False]), td))
    assert td[keys.HELD][0, :, 0].tolist() == [True, True, True]
    td = gate(_gate_td(torch.ones(2, 3), prompt2, yes, td))
    assert td[keys.HELD][0, :, 0].tolist() == [False, True, True]
    with pytest.raises(ValueError, match="min_confidence=1.5 is invalid"):
        GateStep(1.5, dt=0.1, reasoning_key=REASONING)


@pytest.fixture(scope="module")
def tiny_loop(tmp_path_factory):
    """A loop-stage policy on the tiny engine with an anchor reader (untrained)."""
    tiny = make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))
    store = TraceStore(tmp_path_factory.mktemp("traces"), engine=tiny.identity)
    programs, rows, _ = load_programs(tiny, store, [build_corpus().find("go east")], k=1,
                                      sampling=SamplingConfig(max_new_tokens=0), seed=0, rose=8,
                                      cue="The fleet should fly")
    return build_policy(PolicySpec(stage="loop",
                                   backbone=backbone_config("mast", {"hidden": 32, "layers": 2,
                                                                     "heads": 2}),
                                   model=ModelConfig(feedback=FeedbackConfig(hidden=16, rest=""),
                                                     reader=ReaderConfig(anchors=16))),
                        obs_dim=5, engine=tiny, programs=programs, rows=rows).eval()


def _fly(policy, seconds=3.0):
    env = make_env(config=EnvConfig(n_agents=8, batch_size=2), schedule=make_schedule(
        command="go east"))
    env.set_seed(0)
    try:
        return fly(env, policy, duration=seconds)
    finally:
        env.close()


def test_a_gated_fleet_holds_position_and_the_flight_reports_its_confidence(tiny_loop):
    assert set_gate(tiny_loop, 0.0) == 0.0
    free = _fly(tiny_loop)
    m = reading_metrics(free, 0)
    assert 0.0 <= m["confidence_min"] <= m["confidence"] <= 1.0 and "held_share" not in m
    assert set_gate(tiny_loop, 1.0) == 1.0  # no reading is that sure: every robot holds
    held = _fly(tiny_loop)
    assert reading_metrics(held, 1)["held_share"] == 1.0
    speed = lambda r: r["next", *keys.VELOCITY][:, -1].norm(dim=-1).mean()  # noqa: E731
    assert speed(held) < 0.05 < speed(free)
    # the policy flies the same as before once the gate is off again
    set_gate(tiny_loop, 0.0)
    assert torch.equal(_fly(tiny_loop)[keys.ACTION], free[keys.ACTION])


def test_the_gate_needs_an_anchor_reader(tiny_loop):
    reader, tiny_loop.reader = tiny_loop.reader, None
    try:
        assert set_gate(tiny_loop, None) == 0.0  # the default: off where nothing is read
        with pytest.raises(ValueError, match="min_confidence=0.5 needs a policy that reads"):
            set_gate(tiny_loop, 0.5)
    finally:
        tiny_loop.reader = reader


def test_the_live_page_shows_the_confidence_and_says_when_a_command_is_held(tiny_loop):
    from compass_rl.live.session import LiveSession

    schedule = make_schedule(command="go east")
    env = make_env(config=EnvConfig(n_agents=8, batch_size=1), schedule=schedule)
    set_gate(tiny_loop, 1.0)
    try:
        session = LiveSession(env=env, policy=tiny_loop, command=schedule.commands[0])
        session.step()
        frame = json.loads(session.frame)
        assert frame["groups"][0]["held"] is True and 0 <= frame["confidence"] < 1
        assert session.status["level"] == "error"
        assert session.status["text"].startswith("'go east': command not understood")
        session.stop()
    finally:
        set_gate(tiny_loop, 0.0)
        env.close()
