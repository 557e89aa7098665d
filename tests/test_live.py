"""Live flight: the env's per-robot commands, the frame builder, the session's messages and
programs added to a trained policy in flight (the server: tests/test_live_server.py)."""

import dataclasses
import time

import numpy as np
import pytest
import torch

from compass_rl import keys
from compass_rl.config import Command, EnvConfig, ExpertConfig, FeedbackConfig, ModelConfig, ReaderConfig
from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.errors import one_line
from compass_rl.evaluation.faults import FaultyChannel
from compass_rl.evaluation.flight import make_expert
from compass_rl.live import LiveSession, ProgramBank, TraceSettings, build_frame
from compass_rl.language.traces import SamplingConfig, TraceStore
from compass_rl.policies import PolicySpec, build_policy, load_programs
from compass_rl.modules.registry import backbone_config

def expert_session(n=16, command="go east"):
    config = EnvConfig(n_agents=n, batch_size=1)
    first = make_schedule(command=command)
    env = make_env(config=config, schedule=first)
    expert = make_expert(config=ExpertConfig(), env_config=config)
    return LiveSession(env=env, policy=expert, command=first.commands[0], label="expert")


def targets(session):
    session.step()  # the observation after a step carries the new targets
    agents = session._td[keys.AGENTS]
    return (agents["target_heading"][0, :, 0].tolist(), agents["target_speed"][0, :, 0].tolist(),
            agents["prompt_index"][0].tolist())


# ---------------------------------------------------------------- the env's per-robot commands
def test_set_robot_commands_gives_each_robot_its_own_target():
    env = make_env(config=EnvConfig(n_agents=4, batch_size=2),
                   schedule=make_schedule(command="go east"))
    env.reset()
    env.set_robot_commands([0.0, 90.0, 400.0, -90.0], [5.0, 5.0, 2.0, 0.0], [1, 2, 3, -1])
    td = env.step(env.rand_action(env.reset()))["next", keys.AGENTS]
    assert td["target_heading"][..., 0].tolist() == [[0.0, 90.0, 40.0, 270.0]] * 2
    assert td["target_speed"][..., 0].tolist() == [[5.0, 5.0, 2.0, 0.0]] * 2
    assert td["prompt_index"].tolist() == [[1, 2, 3, -1]] * 2
    env.set_robot_commands(torch.tensor([[10.0] * 4, [20.0] * 4]), torch.ones(2, 4),
                           torch.zeros(2, 4, dtype=torch.long))  # [B, N]: one row per fleet
    td = env.step(env.rand_action(env.reset()))["next", keys.AGENTS]
    assert td["target_heading"][:, 0, 0].tolist() == [10.0, 20.0]


@pytest.mark.parametrize("heading, speed, message", [
    ([0.0] * 3, [1.0] * 4, "heading has shape (3,): give one value per robot, [4] or [2, 4]"),
    ([0.0] * 4, [1.0, -1.0, 1.0, 1.0], "speed holds negative values"),
    ([float("nan")] * 4, [1.0] * 4, "heading holds NaN or inf"),
])
def test_set_robot_commands_refuses_bad_tables(heading, speed, message):
    env = make_env(config=EnvConfig(n_agents=4, batch_size=2),
                   schedule=make_schedule(command="go east"))
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[").replace("]", r"\]")):
        env.set_robot_commands(heading, speed, [0] * 4)


# ---------------------------------------------------------------- the frame builder
def test_frame_readouts():
    east, north = Command.from_text("go east"), Command.from_text("go north")
    pos = np.array([[0.0, 0.0], [3.0, 0.0], [100.0, 0.0], [103.0, 0.0]])
    vel = np.array([[5.0, 0.1], [5.0, -0.1], [4.0, 0.0], [6.0, 0.0]])
    frame = build_frame(pos, vel, robot_command=np.zeros(4, dtype=int), commands=[east], r_c=4.0)
    assert frame["fragments"] == 2 and frame["n"] == 4
    assert frame["com"] == [51.5, 0.0] and frame["com_vel"] == [5.0, 0.0]
    assert frame["com_heading"] == 90.0 and frame["heading_error"] == 0.0
    assert frame["mean_speed"] == pytest.approx(5.0, abs=1e-3)
    assert frame["pos"][1] == [3.0, 0.0] and frame["speed"][3] == 6.0
    assert frame["groups"] == [{"command": "go east", "robots": 4, "heading": 90.0, "speed": 5.0,
                                "error": 0.0, "confidence": None, "held": None}]
    assert frame["confidence"] is None  # the expert reads no confidence
    # two headings: no single heading to score the COM against; each group has its own error
    mixed = build_frame(pos, vel, robot_command=np.array([0, 0, 1, 1]), commands=[east, north],
                        r_c=4.0)
    assert mixed["heading_error"] is None
    assert [g["error"] for g in mixed["groups"]] == [0.0, 90.0]
    stopped = build_frame(pos, np.zeros((4, 2)), robot_command=np.zeros(4, dtype=int),
                          commands=[Command.from_text("stop")], r_c=4.0)
    assert stopped["heading_error"] is None and stopped["com_heading"] is None


# ---------------------------------------------------------------- the session's messages
def test_commands_go_through_fly_reader_and_refusals_are_its_one_line():
    session = expert_session()
    reply = session.handle({"type": "command", "text": "  go   west "})
    assert reply == {"type": "info", "message": "the fleet: flying 'go west'"}
    heading, speed, prompt = targets(session)
    assert heading == [270.0] * 16 and speed == [5.0] * 16
    assert prompt == [build_corpus().find("go west").index] * 16
    for text in ("do a barrel roll", "do not go north", "", " ".join(["go north"] * 30)):
        with pytest.raises(ValueError) as refused:
            make_schedule(command=text)
        reply = session.handle({"type": "command", "text": text})
        assert reply == {"type": "error", "message": one_line(refused.value)}
        assert session.status["text"] == one_line(refused.value)
    assert targets(session)[0] == [270.0] * 16  # a refusal leaves the fleet flying
    reply = session.handle({"type": "command", "text": "head for the hills", "heading": 200})
    assert reply["type"] == "info" and targets(session)[0] == [200.0] * 16
    assert session.handle({"type": "command", "text": "x", "heading": "abc"})["message"] \
        .startswith('heading="abc" is invalid')


def test_a_command_to_selected_robots_leaves_the_others_flying_theirs():
    session = expert_session()
    reply = session.handle({"type": "command", "text": "go north", "robots": [0, 1, 2, 3]})
    assert reply["message"] == "4 robots: flying 'go north'"
    heading, _, _ = targets(session)
    assert heading == [0.0] * 4 + [90.0] * 12
    frame = __import__("json").loads(session.frame)
    assert {g["command"]: g["robots"] for g in frame["groups"]} == {"go east": 12, "go north": 4}
    assert frame["heading_error"] is None  # two headings
    session.handle({"type": "command", "text": "head NE"})
    assert [c.text for c in session.commands] == ["head NE"]  # commands nobody flies are dropped
    for robots, message in (([], "no robots selected"),
                            ([99], "robots[0]=99 is invalid: give robot indices, whole numbers "
                                   "in [0, 16)")):
        assert session.handle({"type": "command", "text": "go east", "robots": robots})[
            "message"].startswith(message)


def test_controls_pause_reset_rate_and_faults_without_mast():
    session = expert_session()
    assert session.handle({"type": "pause", "paused": True})["message"] == "paused"
    assert session.paused and '"paused":true' in session.frame
    session.handle({"type": "pause", "paused": False})
    episode = session.episode
    session.step()
    session.handle({"type": "reset"})
    assert session.episode == episode + 1 and '"t":0.0' in session.frame
    assert session.handle({"type": "rate", "value": 4})["message"].startswith("target rate ×4")
    assert session.handle({"type": "rate", "value": 1000}) and session.rate == 16.0
    assert session.handle({"type": "rate", "value": 0})["type"] == "error"
    reply = session.handle({"type": "faults", "loss": 0.1, "delay": 1})
    assert reply["type"] == "error" and "messages of a MAST backbone" in reply["message"]
    assert '"available":false' in session.frame
    assert session.handle({"type": "jump"})["message"].startswith('unknown message type "jump"')
    assert session.handle(None)["type"] == "error"


def test_the_flight_thread_keeps_the_control_rate_and_measures_it():
    session = expert_session(n=8).start()
    try:
        session.handle({"type": "rate", "value": 4.0})  # 40 steps per second
        time.sleep(1.5)
        rates = session.rates()
    finally:
        session.stop()
    assert rates["target_hz"] == 40.0 and 30 < rates["control_hz"] < 44
    assert 3.0 < rates["real_time_factor"] < 4.4 and rates["step_ms"] < 50
    summary = session.summary()
    assert summary["steps"] > 30 and summary["real_time_factor"] > 1


@pytest.mark.parametrize("slow_s, real_time", [(0.5, True), (1.6, False)])
def test_a_slow_reasoning_step_is_made_up_by_the_steps_after_it(slow_s, real_time):
    """One step in ten takes slow_s (a reasoning step), the others are cheap: 0.5 s is made
    up on schedule (real time, on average), 1.6 s is more than CATCH_UP_S behind, so the
    flight falls behind real time and the rates say so."""
    session = expert_session(n=8)
    expert = session.policy

    def reasoning_every_ten(td):
        if session.steps % 10 == 0:
            time.sleep(slow_s)
        return expert(td)

    session.policy = reasoning_every_ten
    session.start()
    try:
        time.sleep(3.5)
    finally:
        session.stop()
    factor = session.summary()["real_time_factor"]
    assert (0.85 < factor < 1.1) if real_time else factor < 0.75, factor


def test_a_failing_step_pauses_the_flight_and_says_why():
    session = expert_session(n=8)
    expert = session.policy

    def broken(td):
        if session.steps >= 3:
            raise ValueError("non-finite action for (fleet, robot) [[0, 1]]")
        return expert(td)

    session.policy = broken
    session.start()
    try:
        deadline = time.time() + 10
        while not session.paused and time.time() < deadline:
            time.sleep(0.05)
    finally:
        session.stop()
    assert session.paused and session.steps == 3
    assert session.status["text"].startswith("the flight stopped: non-finite action")
    assert '"level":"error"' in session.frame


# ---------------------------------------------------------------- a trained policy's programs
@pytest.fixture(scope="module")
def tiny():
    return make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))


def tiny_policy(tiny, store, traces, prompts):
    programs, rows, _ = load_programs(tiny, store, prompts, k=traces.k, sampling=traces.sampling,
                                      seed=traces.seed, rose=traces.rose, cue=traces.cue)
    return build_policy(
        PolicySpec(
            stage="loop",
            backbone=backbone_config("mast", {"hidden": 32, "layers": 2, "heads": 2}),
            model=ModelConfig(
                feedback=FeedbackConfig(hidden=16, rest=""), reader=ReaderConfig(anchors=0)
            ),
        ),
        obs_dim=5,
        engine=tiny,
        programs=programs,
        rows=rows,
    ).eval()


def test_program_bank_adds_free_text_and_corpus_prompts_in_flight(tiny, tmp_path):
    corpus = build_corpus()
    traces = TraceSettings(k=2, sampling=SamplingConfig(max_new_tokens=4), seed=0, rose=8,
                           cue="The fleet should fly")
    store = TraceStore(tmp_path, engine=tiny.identity)
    east = corpus.find("go east")
    policy = tiny_policy(tiny, store, traces, [east])
    bank = ProgramBank(policy, store=store, corpus=corpus, traces=traces)
    rest = policy.rest_feedback(torch.zeros(()), (1,))
    before = policy.reasoner.step(rest, torch.tensor([0]))
    free = Command.from_text("head for the hills", heading=200)
    prepared = bank.prepare(free)
    assert prepared.index == len(corpus) and bank.index_of(free) == len(corpus)
    assert not bank.has(prepared.index)  # prepared, not installed: the flight reads the old
    bank.install(prepared)
    assert bank.has(prepared.index) and bank.has(east.index)
    # the old program's stored keys and values were copied, the new ones encoded
    assert torch.allclose(policy.reasoner.step(rest, torch.tensor([0])), before, atol=1e-5)
    rows = policy.programs.lookup(torch.tensor([[prepared.index] * 2]))[0].tolist()
    fresh = policy.reasoner.full_forward(rest.expand(2, -1),
                                         [prepared.programs[r] for r in rows])
    assert torch.allclose(policy.reasoner.step(rest.expand(2, -1), torch.tensor(rows)), fresh,
                          atol=1e-4)
    second = bank.prepare(Command.from_text("wander about", heading=10))
    assert second.index == len(corpus) + 1


def test_a_new_command_is_encoded_off_the_flight_then_flown(tiny, tmp_path):
    corpus = build_corpus()
    traces = TraceSettings(k=2, sampling=SamplingConfig(max_new_tokens=4), seed=0, rose=8)
    store = TraceStore(tmp_path, engine=tiny.identity)
    policy = tiny_policy(tiny, store, traces, [corpus.find("go east")])
    config = EnvConfig(n_agents=8, batch_size=1)
    first = make_schedule(command="go east")
    session = LiveSession(env=make_env(config=config, schedule=first), policy=policy,
                          command=first.commands[0], label="loop-mast",
                          programs=ProgramBank(policy, store=store, corpus=corpus, traces=traces))
    assert session.fault_reason is None  # MAST on the dense path
    reply = session.handle({"type": "command", "text": "go north"})
    assert reply == {"type": "busy", "message": "encoding 'go north'… (the fleet flies on)"}
    deadline = time.time() + 60
    while session.status["level"] == "busy" and time.time() < deadline:
        session.step()  # the fleet flies the old command meanwhile
        time.sleep(0.05)
    assert session.status == {"id": session.status["id"], "level": "info",
                              "text": "the fleet: flying 'go north'"}
    assert targets(session)[2] == [corpus.find("go north").index] * 8
    assert session.handle({"type": "command", "text": "go east"})["type"] == "info"  # loaded
    with session._lock:  # a command still encoding gives way to a later one for its robots
        assert session.handle({"type": "command", "text": "go west"})["type"] == "busy"
        session.handle({"type": "command", "text": "go east", "robots": [0, 1]})
        session.handle({"type": "command", "text": "go north"})
    done = "encoded 'go west'; later commands fly"
    while session.status["text"] != done and time.time() < deadline + 60:
        time.sleep(0.05)
    assert session.status["text"] == done
    assert targets(session)[0] == [0.0] * 8
    session.handle({"type": "faults", "loss": 0.2, "delay": 2})
    channel = policy.backbone.channel
    assert isinstance(channel, FaultyChannel)
    assert (channel.config.loss, channel.config.delay_steps) == (0.2, 2)
    session.step()
    assert session.handle({"type": "faults", "loss": 2.0, "delay": 0})["message"] == \
        "loss=2.0 is invalid: give a probability in [0, 1]"
    session.handle({"type": "faults", "loss": 0, "delay": 0})
    assert policy.backbone.channel is None
    session.stop()
