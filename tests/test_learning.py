"""Learning happens in the paper's wiring: z into MAST's input MLP, BC alone.

A fixed tiny task (the tiny engine, two commands 180° apart, 8 robots, MAST 2 × 32): the
language stage (f at rest) and the full loop (f = rest + ψ(π), TBPTT through the LM) each
train from fresh weights on expert flights. The BC loss must fall by the stated margin
within the stated updates, and a flight of the learner alone must be off the command by at
most half the untrained policy's heading error (measured: 150° -> 5° and 125° -> 4° after
150 updates). The global generator is seeded, so the result does not depend on which tests
ran before in the process.
"""

import dataclasses
import math

import pytest
import torch

from compass_rl.config import EnvConfig, ExpertConfig, FeedbackConfig, ModelConfig, ReaderConfig
from compass_rl.language.corpus import build_corpus
from compass_rl.training.dagger import DAggerCollector, make_buffer
from compass_rl.config import command_for
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.evaluation.flight import make_expert
from compass_rl.language.headings import heading_error, velocity_to_heading
from compass_rl.training.tbptt import TBPTTTrainer
from compass_rl.evaluation.evaluate import evaluate
from compass_rl.training.aids import calibrate_reasoner
from compass_rl.policies import PolicySpec, build_policy
from compass_rl.modules.registry import backbone_config
from dataclasses import replace

#: The BC loss of the last 10 of UPDATES updates is at most this fraction of the first 5's
#: (the floor is the expert's answer to the random initial velocities: ~0.55 after 150).
LOSS_RATIO = 0.75
UPDATES = 200
STEPS = 20  # control steps per episode and per slice (2 reasoning steps)


@pytest.fixture(scope="module")
def task():
    engine = make_engine(engine_config("tiny"))
    plain = build_corpus(0).select(split="train", klass="plain")
    east = next(p for p in plain if p.heading == 90.0)
    west = next(p for p in plain if p.heading == 270.0)
    return engine, [east, west]


def _policy(engine, prompts, stage):
    programs = [engine.prompt_ids(p.text) for p in prompts]
    rows = {p.index: [i] for i, p in enumerate(prompts)}
    policy = build_policy(
        PolicySpec(
            stage=stage,
            backbone=backbone_config("mast", {"hidden": 32, "layers": 2, "heads": 2}),
            model=ModelConfig(
                context="latent",
                feedback=FeedbackConfig(hidden=16, rest="."),
                reader=ReaderConfig(anchors=0),
            ),
            compute_dtype="float32",
            seed=1,
        ),
        obs_dim=5,
        engine=engine,
        programs=programs,
        rows=rows,
    )
    calibrate_reasoner(policy)
    return policy


def _flight_error(policy, prompts) -> float:
    """Median heading error [deg] of the learner alone, one fleet per command."""
    result = evaluate(policy, prompts, env_config=EnvConfig(n_agents=8, batch_size=1, seed=5),
                      duration=8.0, settle_window=3.0)
    return float(result["summary"]["heading_error_deg"])


def _train(policy, prompts, tmp_path) -> list[float]:
    env = make_env(config=EnvConfig(n_agents=8, batch_size=4, seed=0),
                   schedule=make_schedule(command="go east"))
    expert = make_expert(config=ExpertConfig(), env_config=env.config, relabel=True)
    buffer = make_buffer(capacity=4000, slice_steps=STEPS, batch_slices=4, scratch_dir=tmp_path)
    collector = DAggerCollector(env=env, learner=policy, expert=expert, buffer=buffer,
                                prompts=prompts, episode_steps=STEPS,
                                store_feedback=policy.stage == "loop")
    torch.manual_seed(0)  # the buffer's sampler draws from the global generator
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):  # expert flights: 16 episodes of both commands
        collector.collect(beta=1.0, generator=gen)
    params = [q for q in policy.parameters() if q.requires_grad]
    trainer = TBPTTTrainer(policy=policy, optimizer=torch.optim.AdamW(params, lr=3e-3),
                           scheduler=None, slice_steps=STEPS, a_max=5.0)
    return [trainer.step(buffer.sample())["loss"] for _ in range(UPDATES)]


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["language", "loop"])
def test_bc_loss_falls_and_the_flight_improves_in_the_paper_wiring(task, stage, tmp_path):
    engine, prompts = task
    policy = _policy(engine, prompts, stage)
    assert policy.context_mode == "latent" and policy.backbone.context_dim == engine.hidden_size
    before = _flight_error(policy, prompts)
    losses = _train(policy, prompts, tmp_path)
    first, last = sum(losses[:5]) / 5, sum(losses[-10:]) / 10
    assert last <= LOSS_RATIO * first, (stage, first, last)
    after = _flight_error(policy, prompts)
    assert after <= before / 2, (stage, before, after)


def test_a_linear_reader_folds_into_the_paper_wiring_exactly(task, tmp_path):
    """A backbone that read the command from a linear reader becomes, through init_from, a
    backbone reading z itself (context=latent) that flies exactly the same actions."""
    from compass_rl import keys
    from compass_rl.checkpoint import save_checkpoint
    from compass_rl.training.aids import init_weights_from

    engine, prompts = task
    programs = [engine.prompt_ids(p.text) for p in prompts]
    rows = {p.index: [i] for i, p in enumerate(prompts)}
    spec = PolicySpec(stage="language", compute_dtype="float32",
                      backbone=backbone_config("mast", {"hidden": 32, "layers": 2, "heads": 2}))
    runtime = dict(obs_dim=5, engine=engine, programs=programs, rows=rows)

    def model(context):
        return ModelConfig(context=context, feedback=FeedbackConfig(rest=""),
                           reader=ReaderConfig(hidden=0, anchors=0))

    command = build_policy(replace(spec, model=model("command")), **runtime)
    with torch.no_grad():
        for q in command.reader.parameters():
            q.normal_()
    latent = build_policy(replace(spec, model=model("latent"), seed=3), **runtime)
    save_checkpoint(tmp_path / "command.pt", {"policy": command.state_dict()})
    skipped = init_weights_from(latent, tmp_path / "command.pt")
    assert not [k for k in skipped if k.startswith(("backbone.", "reasoner."))]
    env = make_env(config=EnvConfig(n_agents=8, batch_size=2, seed=0),
                   schedule=[command_for(p) for p in prompts])
    td = env.reset()
    with torch.no_grad():
        a = command(td.clone())[keys.ACTION]
        b = latent(td.clone())[keys.ACTION]
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    assert a.abs().max() > 0.1


def test_the_anchor_reader_folds_into_the_input_mlp_of_the_paper_wiring(task, tmp_path):
    """The reader variant's E([R(z) ‖ x]) becomes one MLP on [z ‖ x]: exactly E([S(z) ‖ x])
    for the distilled student S, and S fits R."""
    from compass_rl import keys
    from compass_rl.training.fold import (distil_reader, fold_into_encoder, fold_reader_from, fold_widths,
                                 stop_gate)
    from compass_rl.modules.backbone import mlp
    from compass_rl.checkpoint import save_checkpoint
    from compass_rl.training.aids import init_weights_from

    engine, prompts = task
    programs = [engine.prompt_ids(p.text) for p in prompts]
    rows = {p.index: [i] for i, p in enumerate(prompts)}
    small = {"hidden": 32, "layers": 2, "heads": 2}
    runtime = dict(obs_dim=5, engine=engine, programs=programs, rows=rows)

    def spec(context, settings):
        return PolicySpec(stage="language", compute_dtype="float32",
                          backbone=backbone_config("mast", settings),
                          model=ModelConfig(context=context, feedback=FeedbackConfig(rest=""),
                                            reader=ReaderConfig(hidden=16, anchors=8)))

    command = build_policy(spec("command", small), **runtime)
    calibrate_reasoner(command)
    widths = fold_widths(reader_hidden=16, student_hidden=24, obs_dim=5, hidden=32)
    latent = build_policy(spec("latent", {**small, "encoder_hidden": widths}), **runtime)
    # the fold itself (stop gate included) is exact for any student
    student = distil_reader(command.reader, torch.randn(8, engine.hidden_size),
                            student_hidden=24, steps=0)[0]
    enc = command.backbone.encoder
    first, second = enc[0].state_dict(), enc[2].state_dict()
    fold_into_encoder(latent.backbone.encoder, student=student, oracle_first=first,
                      oracle_second=second, obs_dim=5)
    z, x = torch.randn(10, engine.hidden_size) * 2, torch.randn(10, 5) * 6
    with torch.no_grad():
        torch.testing.assert_close(latent.backbone.encoder(torch.cat([z, x], -1)),
                                   enc(torch.cat([stop_gate(student(z)), x], -1)),
                                   atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match=r"set backbone.encoder_hidden=\[26, 34, 16, 16, 32\]"):
        fold_into_encoder(mlp([engine.hidden_size + 5, 32, 32]), student=student,
                          oracle_first=first, oracle_second=second, obs_dim=5)
    # from a checkpoint: the folded policy flies as the reader variant does
    save_checkpoint(tmp_path / "command.pt", {"policy": command.state_dict(),
                                             "fingerprint": {"context": "command"}})
    init_weights_from(latent, tmp_path / "command.pt")
    losses = fold_reader_from(latent, tmp_path / "command.pt", prompts, student_hidden=24,
                              steps=300)
    assert losses[-1] < 0.2 * losses[0]
    env = make_env(config=EnvConfig(n_agents=8, batch_size=2, seed=0),
                   schedule=[command_for(p) for p in prompts])
    td = env.reset()
    with torch.no_grad():
        a, b = command(td.clone())[keys.ACTION], latent(td.clone())[keys.ACTION]
    assert (a - b).abs().max() < 0.1 * a.abs().max()


def test_the_stop_gate_passes_cruise_commands_and_folds_exactly():
    """The fold's stop gate: commands at cruise speed pass the gate unchanged, ones read near
    stop leave it as stop, and ``E([stop_gate(S(z)) ‖ x])`` is written exactly as one MLP."""
    from compass_rl.training.fold import distil_reader, fold_into_encoder, fold_widths, stop_gate
    from compass_rl.modules.backbone import mlp
    from compass_rl.modules.reader import CommandReader, oracle_context

    heading = torch.linspace(0, 359, 50)[:, None]
    cruise = oracle_context(heading, torch.full_like(heading, 5.0))
    torch.testing.assert_close(stop_gate(cruise), cruise, atol=1e-4, rtol=0)
    near_stop = torch.tensor([[0.03, -0.02, -0.1], [0.0, 0.04, 0.05], [-0.1, 0.1, 0.0]])
    assert stop_gate(near_stop).abs().max() < 1e-3
    torch.manual_seed(0)
    reader = CommandReader(embedding_dim=12, hidden=16, anchors=8, seed=0)
    student = distil_reader(reader, torch.randn(8, 12), student_hidden=24, steps=0)[0]
    oracle = mlp([3 + 5, 32, 32])
    first, second = oracle[0].state_dict(), oracle[2].state_dict()
    widths = fold_widths(reader_hidden=16, student_hidden=24, obs_dim=5, hidden=32)
    assert widths == (26, 34, 16, 16, 32)
    encoder = mlp([12 + 5, *widths, 32])
    fold_into_encoder(encoder, student=student, oracle_first=first, oracle_second=second,
                      obs_dim=5)
    z, x = torch.randn(10, 12) * 2, torch.randn(10, 5) * 6
    with torch.no_grad():
        torch.testing.assert_close(encoder(torch.cat([z, x], -1)),
                                   oracle(torch.cat([stop_gate(student(z)), x], -1)),
                                   atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match=r"set backbone.encoder_hidden=\[26, 34, 16, 16, 32\]"):
        fold_into_encoder(mlp([12 + 5, 26, 34, 32, 32]), student=student, oracle_first=first,
                          oracle_second=second, obs_dim=5)


def test_distilling_on_blends_follows_the_reader_between_programs():
    """The fold's student, fitted on blends of two programs' z, reads unseen states between
    programs at under a third of its starting distance from the reader."""
    from compass_rl.training.fold import distil_batch, distil_reader
    from compass_rl.modules.reader import CommandReader

    torch.manual_seed(0)
    reader = CommandReader(embedding_dim=16, hidden=16, anchors=8, seed=0)
    with torch.no_grad():
        reader.net[2].weight.mul_(8.0)  # sharp anchor choices, as a fitted reader makes
    z = torch.randn(12, 16) * 2
    gen = torch.Generator().manual_seed(1)
    between = distil_batch(z, batch=2048, noise=0.0, mix=1.0, gen=gen)
    gaps = {}
    for steps in (0, 600):
        student, losses = distil_reader(reader, z, student_hidden=32, steps=steps)
        with torch.no_grad():
            gaps[steps] = (student(between) - reader(between)).square().sum(-1).mean().item()
    assert losses[-1] < 0.5 * losses[0]
    assert gaps[600] < gaps[0] / 3, gaps
    same = distil_batch(z, batch=4, noise=0.0, mix=0.0, gen=torch.Generator().manual_seed(2))
    assert all(any(torch.equal(s, row) for row in z) for s in same)  # mix=0: programs only


def test_feedback_sensitivity_measures_what_the_loop_moves(task):
    from compass_rl.evaluation.diagnostics import command_spread, feedback_sensitivity

    engine, prompts = task
    policy = _policy(engine, prompts, "loop")
    env = make_env(config=EnvConfig(n_agents=8, batch_size=1, seed=5),
                   schedule=command_for(prompts[0]))
    loud = feedback_sensitivity(policy, env, duration=3.0)
    assert loud["steps"] == 2 and loud["dz_feedback"] > 0 and loud["dz_dpi"] > 0
    assert loud["feedback_norm"] > 0.1 * loud["rest_norm"] and loud["f_resolved"] > 0.5
    policy.feedback.start_silent()  # f = rest: the loop then reads the language stage's z
    silent = feedback_sensitivity(policy, env, duration=3.0)
    assert silent["feedback_norm"] == silent["f_resolved"] == silent["dz_feedback"] == 0
    assert silent["action_change"] == 0 and command_spread(policy, [p.index for p in prompts]) > 0
    with pytest.raises(ValueError, match="loop-stage"):
        feedback_sensitivity(_policy(engine, prompts, "language"), env)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_feedback_below_the_lm_dtype_resolution_does_not_reach_z(task, dtype):
    """A ψ(π) a millionth of the token's scale: float32 carries it into z, bfloat16 rounds
    every element of f back to the rest token's, so z and the action do not move."""
    from compass_rl.evaluation.diagnostics import feedback_sensitivity

    _, prompts = task
    engine = make_engine(dataclasses.replace(engine_config("tiny"), dtype=dtype))
    policy = _policy(engine, prompts, "loop")
    with torch.no_grad():
        policy.feedback.net[-1].weight.mul_(1e-6)
        policy.feedback.net[-1].bias.mul_(1e-6)
    env = make_env(config=EnvConfig(n_agents=8, batch_size=1, seed=5),
                   schedule=command_for(prompts[0]))
    stats = feedback_sensitivity(policy, env, duration=3.0)
    assert 0 < stats["feedback_norm"] < 1e-4 * stats["rest_norm"]
    if dtype == "float32":
        assert stats["f_resolved"] > 0.9 and stats["dz_feedback"] > 0
    else:
        assert stats["f_resolved"] == 0 and stats["dz_feedback"] == 0
        assert stats["action_change"] == 0


def test_the_anchor_weights_read_back_the_command():
    """A command's anchor weights, read through the anchors, give its heading exactly and its
    speed within the chord between two anchors; a stop puts all its weight on stop."""
    from compass_rl.modules.reader import CommandReader, oracle_context

    reader = CommandReader(embedding_dim=4, hidden=4, anchors=16)
    heading = torch.tensor([0.0, 11.25, 100.0, 350.0, 0.0])
    speed = torch.tensor([5.0, 5.0, 5.0, 5.0, 0.0])
    command = oracle_context(heading[:, None], speed[:, None])
    weights = reader.anchor_weights(command)
    read = weights @ reader.table
    assert torch.allclose(weights.sum(-1), torch.ones(5))
    assert heading_error(velocity_to_heading(read[:4, :2]), heading[:4]).max() < 1e-3
    assert (read[:4, 2] - 1).abs().max() < 1e-5 and weights[4, -1] == 1
    assert read[:4, :2].norm(dim=-1).min() > math.cos(math.radians(11.25)) - 1e-5


def test_the_anchor_term_fits_stops_sharper_than_the_squared_error():
    """Fitted on the same states and steps, a reader whose loss adds the anchor term
    (``train.reader_kl_weight``) reads its stop states at under half the speed the squared
    error alone leaves, and reads the moving ones as well."""
    from compass_rl.modules.reader import CommandReader, oracle_context

    gen = torch.Generator().manual_seed(0)
    z = torch.randn(96, 16, generator=gen)
    heading = torch.rand(96, generator=gen) * 360
    stop = torch.arange(96) % 4 == 0
    command = oracle_context(heading[:, None], torch.where(stop, 0.0, 5.0)[:, None])
    speed, error = {}, {}
    for weight in (0.0, 1.0):
        reader = CommandReader(embedding_dim=16, hidden=64, anchors=16, seed=0)
        opt = torch.optim.Adam(reader.parameters(), lr=3e-3)
        for _ in range(300):
            loss = reader.error(z, command, weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            read = reader(z)
        speed[weight] = read[stop, 2].max().item() * 5
        error[weight] = heading_error(velocity_to_heading(read[~stop, :2]),
                                      heading[~stop]).median().item()
    assert speed[1.0] < 0.5 * speed[0.0], speed
    assert error[1.0] < max(2 * error[0.0], 1.0), error
