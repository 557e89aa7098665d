"""The paper's ablations: no communication (r_c = 0) and language-only communication."""

import json
import re
import sys
from pathlib import Path

import pytest
import torch
from conftest import manual_text
from tensordict import TensorDict
from recipe_runs import ONE_RUN, SMALL, recipe_args, run

from compass_rl import keys
from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.modules import LanguageOnlyConfig, NeighbourText, backbone_config, make_backbone
from compass_rl.training.tbptt import SliceLoss
from compass_rl.language.draws import draw_prompts
from compass_rl.policies import PolicySpec, build_policy
from compass_rl.config import FeedbackConfig, ModelConfig, ReaderConfig


@pytest.fixture(scope="module")
def tiny():
    return make_engine(engine_config("tiny"))


@pytest.fixture(scope="module")
def prompts():
    return draw_prompts(build_corpus(0), classes=["plain"], split="train", per_class=2, seed=0)


def scene():
    """Robot 0 at the origin; robot 1 2 m east, robot 2 3 m north; robot 3 is 10 m away."""
    pos = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 3.0], [10.0, 0.0]])
    vel = torch.tensor([[5.0, 0.0], [4.0, 1.0], [3.0, -1.0], [0.0, 0.0]])
    return pos, vel


def test_neighbour_text_of_a_constructed_scene(tiny):
    text = NeighbourText(engine=tiny, prompts={0: "go east"}, config=LanguageOnlyConfig())
    lines = text.describe(*scene())
    assert lines[0] == ("My state: pos (0.0, 0.0), velocity (5.0, 0.0), "
                        "Neighbor1: relative pos (2.0, 0.0), velocity (4.0, 1.0), "
                        "Neighbor2: relative pos (0.0, 3.0), velocity (3.0, -1.0), "
                        "Average neighbor vel (3.5, 0.0).")
    assert lines[3] == "My state: pos (10.0, 0.0), velocity (0.0, 0.0), No neighbors."
    capped = NeighbourText(engine=tiny, prompts={0: "go east"},
                           config=LanguageOnlyConfig(text_neighbors=1, decimals=0))
    assert capped.describe(*scene())[0] == ("My state: pos (0, 0), velocity (5, 0), Neighbor1: "
                                            "relative pos (2, 0), velocity (4, 1), Average "
                                            "neighbor vel (4, 0).")  # average over all within
    ids = text.programs(*(t[None] for t in scene()), torch.zeros(1, 4, dtype=torch.long))
    assert len(ids) == 4 and "Neighbor2" in tiny.tokenizer.decode(ids[0])
    assert "go east" in tiny.tokenizer.decode(ids[0])


def test_nocomm_sees_only_itself():
    bb = make_backbone(backbone_config("nocomm", {**SMALL, "heads": 2}), context_dim=3, obs_dim=5)
    pos, vel = scene()
    obs = torch.randn(1, 4, 5)
    ctx = torch.randn(1, 4, 3)
    base = bb.act(bb.tokens(ctx, obs, pos[None]))
    other = obs.clone()
    other[..., 2:] += 3.0  # neighbour statistics (mu, v_e) change, own velocity does not
    moved = pos[None].clone()
    moved[:, 1:] += 1.0  # the others move
    ctx2 = ctx.clone()
    ctx2[:, 1:] += 1.0
    assert torch.allclose(bb.act(bb.tokens(ctx2, other, moved))[:, 0], base[:, 0], atol=1e-6)
    with pytest.raises(ValueError, match="r_c = 0 by definition"):
        backbone_config("nocomm", {"r_c": 4.0})


def language_only_policy(tiny, prompts):
    programs = [tiny.prompt_ids(p.text) for p in prompts]
    rows = {p.index: [i] for i, p in enumerate(prompts)}
    return build_policy(
        PolicySpec(
            stage="language",
            backbone=backbone_config("language_only", SMALL),
            model=ModelConfig(
                context="latent", feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)
            ),
        ),
        obs_dim=5,
        engine=tiny,
        programs=programs,
        rows=rows,
        prompt_texts={p.index: p.text for p in prompts},
    )


def state(prompts, pos, vel, t=0.0):
    n = pos.shape[0]
    obs = torch.cat([vel, torch.zeros(n, 3)], -1)
    return TensorDict({"agents": {"observation": obs[None], "position": pos[None],
                                  "target_heading": torch.full((1, n, 1), 90.0),
                                  "target_speed": torch.full((1, n, 1), 5.0),
                                  "prompt_index": torch.full((1, n), prompts[0].index),
                                  "expert_action": torch.zeros(1, n, 2)},
                       "time": torch.full((1, 1), t)}, batch_size=[1])


def test_language_only_hears_neighbours_through_text_only(tiny, prompts):
    policy = language_only_policy(tiny, prompts)
    pos, vel = scene()
    base = policy(state(prompts, pos, vel))
    moved_vel = vel.clone()
    moved_vel[1] = torch.tensor([-4.0, 2.0])  # robot 1 (robot 0's neighbour) turns
    turned = policy(state(prompts, pos, moved_vel))
    z0, z1 = base[("recurrent", "z")], turned[("recurrent", "z")]
    assert not torch.allclose(z0[0, 0], z1[0, 0])  # robot 0 read it in its prompt
    assert torch.allclose(z0[0, 3], z1[0, 3], atol=1e-4)  # robot 3 is out of text range
    # and the readout itself hears nobody: robot 3's action is unchanged too
    assert torch.allclose(base[keys.ACTION][0, 3], turned[keys.ACTION][0, 3], atol=1e-4)


def test_language_only_recomputes_z_at_every_reasoning_step_with_gradient(tiny, prompts):
    policy = language_only_policy(tiny, prompts)
    pos, vel = scene()
    steps = [state(prompts, pos + 0.5 * k * vel, vel, t=0.1 * k) for k in range(20)]
    batch = torch.stack(steps, dim=1).reshape(-1)  # one slice of 20 steps = 2 reasoning steps
    loss_module = SliceLoss(policy=policy, slice_steps=20, a_max=5.0)
    calls = []
    original = policy.describer.programs
    policy.describer.programs = lambda *a: calls.append(1) or original(*a)
    loss_module(batch)["loss_bc"].backward()
    assert len(calls) == 2  # t = 0 and t = 1 s
    assert policy.reasoner.goal.grad.abs().sum() > 0


def _collected_slices(policy, prompts, tmp_path, *, episodes=4):
    """Expert-flown episodes of the language-only ablation on the tiny engine (8 robots,
    2 s = 2 reasoning steps each) in a buffer, stored with every robot's z."""
    from compass_rl.config import EnvConfig, ExpertConfig
    from compass_rl.training.dagger import DAggerCollector, make_buffer
    from compass_rl.envs import make_env
    from compass_rl.envs.builders import make_schedule
    from compass_rl.evaluation.flight import make_expert

    env = make_env(config=EnvConfig(n_agents=8, batch_size=2, seed=0, density=0.5),
                   schedule=make_schedule(command="go east"))
    expert = make_expert(config=ExpertConfig(), env_config=env.config, relabel=True)
    buffer = make_buffer(capacity=2000, slice_steps=20, batch_slices=2, scratch_dir=tmp_path)
    collector = DAggerCollector(env=env, learner=policy, expert=expert, buffer=buffer,
                                prompts=list(prompts), episode_steps=20,
                                store_feedback=False, store_z=True)
    gen = torch.Generator().manual_seed(0)
    for _ in range(episodes // 2):
        collector.collect(beta=1.0, generator=gen)
    return buffer


def test_replayed_z_gives_the_loss_of_the_re_encoded_text(tiny, prompts, tmp_path):
    """train.replay_z: the loss on the stored z equals the loss of re-encoding every robot's
    neighbour text (g fixed), and no LM pass runs."""
    policy = language_only_policy(tiny, prompts)
    policy.reasoner.requires_grad_(False)
    torch.manual_seed(0)
    batch = _collected_slices(policy, prompts, tmp_path).sample()
    assert batch.get(keys.Z).shape[-1] == tiny.hidden_size
    encoded = SliceLoss(policy=policy, slice_steps=20, a_max=5.0)(batch)["loss_bc"]
    calls = []
    original = policy.describer.programs
    policy.describer.programs = lambda *a: calls.append(1) or original(*a)
    replayed = SliceLoss(policy=policy, slice_steps=20, a_max=5.0,
                         replay_z=True)(batch)["loss_bc"]
    assert calls == [] and torch.allclose(replayed, encoded, rtol=1e-4)
    with pytest.raises(ValueError, match="replay_z reads stored z in the language stage"):
        SliceLoss(policy=policy, slice_steps=20, a_max=5.0, replay_z=True, aux_weight=1.0)


def test_language_only_learns_from_replayed_z(tiny, prompts, tmp_path):
    """BC on the stored z: the readout's loss falls by at least 15 % within 150 updates
    (measured on this task: 9.3 -> 6.7, mean of the first 5 against the last 10; the floor
    is the expert's answer to neighbours the tiny engine's z barely carries)."""
    from compass_rl.training.tbptt import TBPTTTrainer

    policy = language_only_policy(tiny, prompts)
    policy.reasoner.requires_grad_(False)
    torch.manual_seed(0)
    buffer = _collected_slices(policy, prompts, tmp_path, episodes=8)
    params = [q for q in policy.parameters() if q.requires_grad]
    trainer = TBPTTTrainer(policy=policy, optimizer=torch.optim.AdamW(params, lr=3e-3),
                           scheduler=None, slice_steps=20, a_max=5.0, replay_z=True)
    losses = [trainer.step(buffer.sample())["loss"] for _ in range(150)]
    first, last = sum(losses[:5]) / 5, sum(losses[-10:]) / 10
    assert last <= 0.85 * first, (first, last)
    assert policy.reasoner.goal.grad is None


def test_language_only_rejects_other_stages_and_contexts(tiny, prompts):
    with pytest.raises(ValueError, match="trains only in stage language"):
        build_policy(
            PolicySpec(
                stage="loop",
                backbone=backbone_config("language_only", SMALL),
                model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
            ),
            obs_dim=5,
        )
    with pytest.raises(ValueError, match="pass model.context=latent"):
        build_policy(
            PolicySpec(
                stage="language",
                backbone=backbone_config("language_only", SMALL),
                model=ModelConfig(
                    context="command",
                    feedback=FeedbackConfig(rest=""),
                    reader=ReaderConfig(anchors=0),
                ),
            ),
            obs_dim=5,
        )
    with pytest.raises(ValueError, match="r_c must be 0"):
        backbone_config("language_only", {"r_c": 4.0})


@pytest.mark.slow
def test_readme_ablation_commands_train_and_fly(tmp_path):
    """README "Baselines": the two ablation trainings, verbatim but tiny and short, then
    fly.py flies each checkpoint."""
    root = Path(__file__).resolve().parents[1]
    block = re.search(r"## Baselines.*?```bash\n(.*?)```", manual_text(),
                      re.S).group(1)
    lines = [line.split() for line in block.splitlines() if line.strip()]
    assert [line[2].split("=")[1] for line in lines] == ["nocomm", "language_only"]
    small = [a for a in recipe_args("X", tmp_path / "traces")[2:] if a not in ("out_dir=X", ONE_RUN)]
    for line in lines:
        line = [a.replace("outputs/", f"{tmp_path}/") for a in line]
        proc = run([sys.executable, *line[1:], *small, "train.epochs=1"])
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-3000:]}"
        summary = json.loads(proc.stdout.strip().splitlines()[-1])
        assert summary["backbone"] == line[2].split("=")[1] and summary["stage"] == "language"
        out = next(a.split("=", 1)[1] for a in line if a.startswith("out_dir="))
        fly = run([sys.executable, "recipes/fly.py", f"checkpoint={out}/checkpoints/last.pt",
                   "command=go east", "n_agents=8", "duration=2", "progress=false",
                   f"out_dir={tmp_path / ('fly-' + summary['backbone'])}"])
        assert fly.returncode == 0, fly.stderr[-3000:]
        assert json.loads(fly.stdout.strip().splitlines()[-1])["policy"] == \
            f"language-{summary['backbone']}"
