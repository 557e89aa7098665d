"""Training components: DAgger, TBPTT, the policy pipeline, the reader and ψ (tiny engine,
small backbones)."""

import dataclasses
import functools
from collections import Counter

import pytest
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torchrl.objectives import LossModule

from compass_rl import keys
from compass_rl.config import EnvConfig, ExpertConfig, FeedbackConfig, GoalConfig, ModelConfig, ReaderConfig
from compass_rl.language.corpus import build_corpus
from compass_rl.training.dagger import BetaConfig, BetaSchedule, DAggerCollector, make_buffer
from compass_rl.config import command_for
from compass_rl.distributed import DistInfo, wrap_ddp
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.envs.dynamics import clip_norm
from compass_rl.evaluation.flight import make_expert
from compass_rl.modules import backbone_config, make_backbone
from compass_rl.modules.policy import REC_FEEDBACK, CompassPolicy, ProgramTable
from compass_rl.modules.reader import CommandReader
from compass_rl.training.tbptt import SliceLoss, TBPTTTrainer
from compass_rl.checkpoint import save_checkpoint
from compass_rl.errors import ConfigError
from compass_rl.language.traces import SamplingConfig, TraceStore
from compass_rl.training.aids import balance_classes, calibrate_reasoner, init_weights_from, FIT_WINDOW, pretrain_reader, reader_fit_loss, reader_fit_warning
from compass_rl.language.draws import draw_prompts
from compass_rl.policies import PolicySpec, build_policy, cue_texts, load_programs

from recipe_runs import ROOT, SMALL, small_settings


@pytest.fixture(scope="module")
def tiny():
    return make_engine(engine_config("tiny"))


@pytest.fixture(scope="module")
def tiny32():
    """The tiny engine in float32, for comparisons to the last digit: bf16 rounds a step
    differently by batch shape, float32 agrees across batchings."""
    return make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))


@pytest.fixture(scope="module")
def prompts():
    return draw_prompts(build_corpus(0), classes=["plain", "hold"], split="train", per_class=2,
                        seed=0)


MOVING = ["plain", "abbreviation", "opposite", "map", "clock", "numeric"]


def test_draws_spread_over_the_rose_and_templates_and_differ_by_class():
    corpus = build_corpus(0)
    sector = lambda p: round(p.heading / 45) % 8  # noqa: E731
    test = draw_prompts(corpus, classes=MOVING + ["hold"], split="test", per_class=16, seed=0)
    positions = {}
    for klass in MOVING:
        drawn = [p for p in test if p.klass == klass]
        assert sorted(Counter(map(sector, drawn)).values()) == [2] * 8, klass
        assert sum(p.heldout_template for p in drawn) == 8, klass
        pool = corpus.select(split="test", klass=klass)
        positions[klass] = tuple(pool.index(p) for p in drawn)
    # pools laid out alike do not give every class the same picks
    assert len(set(positions.values())) == len(MOVING)
    assert sum(p.klass == "hold" for p in test) == 6  # all of Hold's test split
    few = draw_prompts(corpus, classes=["plain"], split="train", per_class=12, seed=3)
    assert sorted(Counter(map(sector, few)).values()) == [1] * 4 + [2] * 4
    assert few == draw_prompts(corpus, classes=["plain"], split="train", per_class=12, seed=3)
    assert few != draw_prompts(corpus, classes=["plain"], split="train", per_class=12, seed=4)


def test_a_per_class_mapping_gives_each_class_its_own_count():
    """``data.prompts_per_class`` as {class: count}: each class draws its own, the same
    prompts as a draw of that count alone; a class left out is refused in one line."""
    corpus = build_corpus(0)
    counts = {"plain": 8, "numeric": 40, "hold": None}
    drawn = draw_prompts(corpus, classes=list(counts), split="train", per_class=counts, seed=0)
    assert Counter(p.klass for p in drawn) == {"plain": 8, "numeric": 40, "hold": 13}
    assert [p for p in drawn if p.klass == "numeric"] == draw_prompts(
        corpus, classes=["numeric"], split="train", per_class=40, seed=0)
    with pytest.raises(ConfigError, match="name no count for clock: give every class"):
        draw_prompts(corpus, classes=["plain", "clock"], split="train", per_class={"plain": 8},
                     seed=0)


def loop_policy(tiny, prompts, name="mast"):
    programs = [tiny.prompt_ids(p.text) + [65 + k] for p in prompts for k in range(2)]
    rows = {p.index: [2 * i, 2 * i + 1] for i, p in enumerate(prompts)}
    return build_policy(
        PolicySpec(
            stage="loop",
            backbone=backbone_config(name, small_settings(name)),
            model=ModelConfig(
                feedback=FeedbackConfig(hidden=16, rest=""), reader=ReaderConfig(anchors=0)
            ),
        ),
        obs_dim=5,
        engine=tiny,
        programs=programs,
        rows=rows,
    )


def collect(policy, prompts, tmp_path, *, beta, steps=20, n=8):
    env = make_env(config=EnvConfig(n_agents=n, batch_size=2), schedule=make_schedule(command="go east"))
    expert = make_expert(config=ExpertConfig(), env_config=env.config, relabel=True)
    buffer = make_buffer(capacity=1000, slice_steps=steps, batch_slices=2, scratch_dir=tmp_path)
    collector = DAggerCollector(env=env, learner=policy, expert=expert, buffer=buffer,
                                prompts=prompts, episode_steps=steps,
                                store_feedback=policy.stage == "loop")
    stats = collector.collect(beta=beta, generator=torch.Generator().manual_seed(0))
    return buffer, expert, stats


def test_dagger_relabels_the_states_the_learner_visited(tiny, prompts, tmp_path):
    policy = loop_policy(tiny, prompts)
    buffer, expert, stats = collect(policy, prompts, tmp_path, beta=0.0)
    assert stats["learner_share"] == 1.0 and len(buffer) == 2 * 20
    stored = buffer[:]
    relabelled = expert(stored.clone().exclude((keys.AGENTS, "expert_action")))
    assert torch.allclose(relabelled[keys.EXPERT_ACTION], stored[keys.EXPERT_ACTION], atol=1e-6)
    # The learner flew: the visited states are not the expert's own trajectory.
    expert_buffer, _, expert_stats = collect(policy, prompts, tmp_path / "e", beta=1.0)
    assert expert_stats["learner_share"] == 0.0
    assert not torch.allclose(expert_buffer[:][keys.POSITION], stored[keys.POSITION])
    # Each episode of each fleet is one trajectory; the robots got their prompts.
    assert sorted(set(stored["traj_id"].tolist())) == [0, 1]
    assert set(stored[keys.PROMPT_INDEX].unique().tolist()) <= {p.index for p in prompts}


def test_a_fleet_commanded_with_partner_prompts_reads_several_phrasings(tiny, tmp_path):
    corpus = build_corpus(0)
    pool = draw_prompts(corpus, classes=["plain", "clock", "numeric", "hold"], split="train",
                        per_class=24, seed=0)
    by_index = {p.index: p for p in pool}
    moving = [p for p in pool if p.klass == "plain"][:2]
    partners = {p.index: tuple(q for q in pool if q.index != p.index and (q.heading, q.speed)
                               == (p.heading, p.speed))[:3] for p in moving}
    commands = [command_for(p, partners[p.index]) for p in moving]
    assert all(len(partners[p.index]) == 3 for p in moving)
    # a collected round: robot i of a fleet reads phrasing i mod 4, labelled with one command
    policy = loop_policy(tiny, pool)
    env = make_env(config=EnvConfig(n_agents=8, batch_size=2), schedule=make_schedule(command="go east"))
    expert = make_expert(config=ExpertConfig(), env_config=env.config, relabel=True)
    buffer = make_buffer(capacity=200, slice_steps=5, batch_slices=2, scratch_dir=tmp_path)
    collector = DAggerCollector(env=env, learner=policy, expert=expert, buffer=buffer,
                                prompts=moving, commands=commands,
                                episode_steps=5, store_feedback=True)
    collector.collect(beta=0.5, generator=torch.Generator().manual_seed(0))
    stored = buffer[:]
    read = stored[keys.PROMPT_INDEX][:, :4]  # [fleet-steps, robots 0-3]
    assert all(len(set(row)) == 4 for row in read.tolist())
    assert torch.equal(read, stored[keys.PROMPT_INDEX][:, 4:])
    headings = {round(by_index[i].heading, 3) for i in read.unique().tolist()}
    assert headings <= {round(p.heading, 3) for p in moving}
    with pytest.raises(ValueError, match="one schedule per prompt"):
        DAggerCollector(env=env, learner=policy, expert=expert, buffer=buffer, prompts=moving,
                        commands=commands[:1], episode_steps=5, store_feedback=True)


def test_a_list_of_cues_gives_neighbouring_robots_different_cues(tiny, tmp_path):
    east = build_corpus(0).find("go east")
    store = TraceStore(tmp_path, engine=tiny.identity)
    cues = ["The fleet should fly", "So the fleet heads", "The right option is"]
    load = dict(k=2, sampling=SamplingConfig(max_new_tokens=4), seed=0, rose=8)
    one, one_rows, _ = load_programs(tiny, store, [east], cue=cues[0], **load)
    programs, rows, _ = load_programs(tiny, store, [east], cue=cues, **load)
    assert len(rows[east.index]) == 6 and len(set(map(tuple, programs))) == 6
    ids = [tiny.tokenizer(c, add_special_tokens=False)["input_ids"] for c in cues]
    table = ProgramTable(rows)
    read = table.lookup(torch.tensor([[east.index] * 12]))[0].tolist()
    for robot, row in enumerate(read):  # robot i: cue i mod 3 after trace (i // 3) mod 2
        cue, trace = ids[robot % 3], one[one_rows[east.index][(robot // 3) % 2]]
        assert programs[row] == trace[:len(trace) - len(ids[0])] + cue
    # one cue given as a list of one is the single cue
    assert load_programs(tiny, store, [east], cue=cues[:1], **load)[0] == one
    for bad in ([], ["go", 3]):
        with pytest.raises(ConfigError, match="traces.cue"):
            cue_texts(bad)
    with pytest.raises(ConfigError, match="one text"):
        build_policy(
            PolicySpec(
                stage="language",
                backbone=backbone_config("language_only"),
                model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
                cue=cues,
            ),
            obs_dim=5,
            engine=tiny,
            programs=programs,
            rows=rows,
            prompt_texts={east.index: east.text},
        )


def test_tbptt_gradients_cross_reasoning_steps_and_stop_at_the_slice_start(tiny, prompts,
                                                                           tmp_path):
    policy = loop_policy(tiny, prompts)
    buffer, _, _ = collect(policy, prompts, tmp_path, beta=1.0, steps=20)
    batch = buffer[:].clone()  # two whole 20-step episodes = 2 slices of 2 reasoning steps
    batch[keys.FEEDBACK] = batch[keys.FEEDBACK].clone().requires_grad_(True)
    trainer = TBPTTTrainer(policy=policy, optimizer=torch.optim.SGD(policy.parameters(), lr=0.0),
                           scheduler=None, slice_steps=20, a_max=5.0)
    trainer.loss(batch).backward()
    psi_grad = sum(p.grad.abs().sum() for p in policy.feedback.parameters())
    assert psi_grad > 0 and policy.reasoner.goal.grad.abs().sum() > 0
    # The stored f at each slice start gets gradient only there (t = 0): truncation.
    f_grad = batch[keys.FEEDBACK].grad.reshape(2, 20, 8, -1).abs().sum((-1, -2))
    assert (f_grad[:, 0] > 0).all() and (f_grad[:, 1:] == 0).all()
    # A slice of one reasoning step gives psi no gradient at all.
    policy.zero_grad()
    short = TBPTTTrainer(policy=policy, optimizer=torch.optim.SGD(policy.parameters(), lr=0.0),
                         scheduler=None, slice_steps=10, a_max=5.0)
    short.loss(buffer[:].reshape(4, 10)[:, :10].reshape(-1)).backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in policy.feedback.parameters())


def test_feed_forward_stages_score_every_step_at_once_as_stepping_would(tiny, prompts,
                                                                        tmp_path):
    programs = [tiny.prompt_ids(p.text) for p in prompts]
    rows = {p.index: [i] for i, p in enumerate(prompts)}
    language = build_policy(
        PolicySpec(
            stage="language",
            backbone=backbone_config("mast", small_settings("mast")),
            model=ModelConfig(
                context="command",
                feedback=FeedbackConfig(rest=""),
                reader=ReaderConfig(hidden=16, anchors=0),
            ),
        ),
        obs_dim=5,
        engine=tiny,
        programs=programs,
        rows=rows,
    )
    oracle = build_policy(
        PolicySpec(
            stage="oracle",
            backbone=backbone_config("mast", small_settings("mast")),
            model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
        ),
        obs_dim=5,
    )
    for policy in (language, oracle):
        buffer, _, _ = collect(policy, prompts, tmp_path / policy.stage, beta=0.5, steps=20)
        batch = buffer[:]  # two 20-step episodes
        slices = batch.reshape(2, 20)
        z = None
        if policy.stage == "language":
            first = slices[:, 0]
            rest = policy.rest_feedback(first.get(keys.POSITION),
                                        first.get(keys.PROMPT_INDEX).shape)
            z = policy.reason(rest, first.get(keys.PROMPT_INDEX), first)
        stepped = 0.0
        for t in range(20):  # the reference: one backbone call per step
            step = slices[:, t]
            pi = policy.backbone.tokens(policy.context(step, z), step.get(keys.OBSERVATION),
                                        step.get(keys.POSITION))
            target = clip_norm(step.get(keys.EXPERT_ACTION), 5.0)
            stepped = stepped + (policy.backbone.act(pi) - target).square().sum(-1).mean() / 20
        loss = SliceLoss(policy=policy, slice_steps=20, a_max=5.0)(batch)["loss_bc"]
        assert torch.allclose(loss, stepped, rtol=1e-5), policy.stage
        loss.backward()
        assert all(q.grad is not None for q in policy.backbone.parameters())
    # the oracle's buffer draws fleet-steps one by one, from both episodes
    steps = make_buffer(capacity=100, slice_steps=1, batch_slices=40, scratch_dir=tmp_path / "s")
    steps.extend(batch)
    assert set(steps.sample()["traj_id"].tolist()) == {0, 1}
    with pytest.raises(ValueError, match="batch_slices=0"):
        make_buffer(capacity=100, slice_steps=20, batch_slices=0, scratch_dir=tmp_path / "bad")


def test_rollout_and_tbptt_run_one_recurrence_and_give_the_same_actions(tiny, prompts):
    """The loop stage flown for 25 steps (reasoning at 0, 10 and 20), then the same states
    as one slice through SliceLoss.unroll: the same actions at every step, so rollout and
    training cannot disagree about the loop."""
    policy = loop_policy(tiny, prompts).eval()
    env = make_env(config=EnvConfig(n_agents=8, batch_size=2),
                   schedule=[make_schedule(command=prompts[0].text),
                             make_schedule(command=prompts[1].text)])
    with torch.no_grad():
        rollout = env.rollout(25, policy)  # torchrl's rollout keeps the recurrent state
        slices = rollout.select(keys.OBSERVATION, keys.POSITION, keys.PROMPT_INDEX,
                                keys.TARGET_HEADING, keys.TARGET_SPEED, keys.TIME)
        slices.set(keys.FEEDBACK, rollout.get(REC_FEEDBACK))
        actions, _ = SliceLoss(policy=policy, slice_steps=25, a_max=5.0).unroll(slices)
    assert actions.shape == rollout.get(keys.ACTION).shape == (2, 25, 8, 2)
    assert torch.allclose(actions, rollout.get(keys.ACTION), atol=1e-5)
    # the feedback loop acted: the tokens of the later reasoning steps are not the rest token
    assert not torch.allclose(rollout.get(REC_FEEDBACK)[:, 10], rollout.get(REC_FEEDBACK)[:, 0])


def test_the_policy_is_its_pipeline_and_a_swapped_part_flies(tiny, prompts):
    """policy(td) runs policy.pipeline (FeedbackStep, ReasonStep, ContextStep, the backbone,
    CarryState) and keeps only its out_keys; assigning a backbone swaps it in the pipeline."""
    policy = loop_policy(tiny, prompts).eval()
    names = [type(step).__name__ for step in policy.pipeline]
    assert names == ["FeedbackStep", "ReasonStep", "ContextStep", "MASTPolicy", "CarryState"]
    env = make_env(config=EnvConfig(n_agents=8, batch_size=2),
                   schedule=make_schedule(command=prompts[0].text))
    td = env.reset()
    with torch.no_grad():
        full = policy.pipeline(td.clone())
        out = policy(td.clone())
    assert torch.equal(out.get(keys.ACTION), full.get(keys.ACTION))
    assert keys.Z in full.keys(include_nested=True) and keys.Z not in out.keys(include_nested=True)
    assert torch.equal(out.get(REC_FEEDBACK), full.get(keys.FEEDBACK))
    gnn = make_backbone(backbone_config("gnn", small_settings("gnn")),
                        context_dim=tiny.hidden_size, obs_dim=5)
    policy.backbone = gnn
    assert [type(step).__name__ for step in policy.pipeline][3] == "GNNPolicy"
    with torch.no_grad():
        swapped = policy(td.clone()).get(keys.ACTION)
        expected = gnn.act(gnn.tokens(full.get(keys.CONTEXT), td.get(keys.OBSERVATION),
                                      td.get(keys.POSITION)))
    assert torch.allclose(swapped, expected, atol=1e-6)


def recipe_config(*overrides: str):
    """The recipe's composed config with ``overrides``, for the small policies built here
    (``model.reader.anchors=0``: no anchor term)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        return compose(config_name="dagger_bc",
                       overrides=["loss.reader_kl_weight=0", *overrides])


@pytest.mark.parametrize(("backbone_lr", "goal_lr"), [(None, None), (1e-5, None), (None, 0.0)])
def test_the_backbone_and_g_learn_at_their_own_rates_when_set(tiny, prompts, backbone_lr, goal_lr):
    from compass_rl.training.parts import make_trainer

    rates = [f"train.{key}={'null' if v is None else v}"
             for key, v in (("backbone_lr", backbone_lr), ("goal_lr", goal_lr))]
    cfg = recipe_config("stage=loop", *rates)
    policy = loop_policy(tiny, prompts)
    groups = make_trainer(cfg, policy).optimizer.param_groups
    lr_of = {id(q): g["lr"] for g in groups for q in g["params"]}
    trainable = [q for q in policy.parameters() if q.requires_grad]
    assert len(lr_of) == len(trainable) == sum(len(g["params"]) for g in groups)
    assert {lr_of[id(q)] for q in policy.feedback.parameters()} == {cfg.train.feedback_lr}
    assert {lr_of[id(q)] for q in policy.backbone.parameters()} == {backbone_lr or cfg.train.lr}
    assert lr_of[id(policy.reasoner.goal)] == (cfg.train.lr if goal_lr is None else goal_lr)
    if policy.reader is not None:
        assert {lr_of[id(q)] for q in policy.reader.parameters()} == {cfg.train.lr}


def test_goal_lr_zero_keeps_g_while_the_rest_learns(tiny, prompts, tmp_path):
    from compass_rl.training.parts import make_trainer

    cfg = recipe_config("stage=loop", "train.goal_lr=0")
    policy = loop_policy(tiny, prompts)
    buffer, _, _ = collect(policy, prompts, tmp_path, beta=1.0)
    goal = policy.reasoner.goal.detach().clone()
    backbone = [q.detach().clone() for q in policy.backbone.parameters()]
    trainer = make_trainer(cfg, policy)
    trainer.step(buffer[:].clone())
    assert torch.equal(policy.reasoner.goal, goal)
    assert policy.reasoner.goal.grad is not None and policy.reasoner.goal.grad.abs().sum() > 0
    assert any(not torch.equal(q, b) for q, b in zip(policy.backbone.parameters(), backbone))


def test_nan_loss_stops_before_any_update(tiny, prompts, tmp_path):
    policy = loop_policy(tiny, prompts)
    buffer, _, _ = collect(policy, prompts, tmp_path, beta=1.0)
    batch = buffer[:].clone()
    batch[keys.OBSERVATION] = batch[keys.OBSERVATION] * float("nan")
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    trainer = TBPTTTrainer(policy=policy, optimizer=torch.optim.AdamW(policy.parameters()),
                           scheduler=None, slice_steps=20, a_max=5.0)
    with pytest.raises(FloatingPointError, match="non-finite loss"):
        trainer.step(batch)
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in before.items())


def test_beta_drops_only_when_the_learner_keeps_up():
    beta = BetaSchedule(BetaConfig(decay=0.5, keep_up_heading_deg=10.0, keep_up_fragments=1))
    assert not beta.update({"heading_error_deg": 25.0, "fragments": 1}) and beta.beta == 1.0
    assert not beta.update({"heading_error_deg": 3.0, "fragments": 4}) and beta.beta == 1.0
    assert beta.update({"heading_error_deg": 3.0, "fragments": 1}) and beta.beta == 0.5
    with pytest.raises(ValueError, match="start"):
        BetaConfig(start=1.5)


def test_program_table_cycles_each_prompts_rows_and_names_missing_prompts():
    table = ProgramTable({4: [0, 1, 2], 7: [3], -1: [5]})
    rows = table.lookup(torch.tensor([[4, 4, 4, 4, 7, -1]]))
    assert rows.tolist() == [[0, 1, 2, 0, 3, 5]]
    # robots of two prompts alternating: each prompt's robots still read every row in turn
    assert table.lookup(torch.tensor([[4, 7, 4, 7, 4, 7, 4]])).tolist() == [[0, 3, 1, 3, 2, 3, 0]]
    fleet = torch.tensor([4, 4, 4, 4, 7, 7, 7, 7] * 2)
    rows = table.lookup(torch.stack([fleet, fleet.flip(0)]))  # a batch of fleets, each apart
    assert rows.tolist() == [[0, 1, 2, 0, 3, 3, 3, 3, 1, 2, 0, 1, 3, 3, 3, 3],
                             [3, 3, 3, 3, 0, 1, 2, 0, 3, 3, 3, 3, 1, 2, 0, 1]]
    with pytest.raises(KeyError, match=r"\[5\].*generate_traces"):
        table.lookup(torch.tensor([[5]]))


def test_policy_checks_its_stage_and_context():
    with pytest.raises(ValueError, match="stage='planning' is unknown"):
        build_policy(
            PolicySpec(
                stage="planning",
                backbone=backbone_config("mast"),
                model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
            ),
            obs_dim=5,
        )
    with pytest.raises(ValueError, match="needs an engine"):
        build_policy(
            PolicySpec(
                stage="loop",
                backbone=backbone_config("mast"),
                model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
            ),
            obs_dim=5,
        )
    oracle = build_policy(
        PolicySpec(
            stage="oracle",
            backbone=backbone_config("mlp", SMALL),
            model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
        ),
        obs_dim=5,
    )
    with pytest.raises(ValueError, match="context_dim=3"):
        CompassPolicy(backbone=loop_backbone_of_width(64), stage="oracle")
    assert oracle.label == "oracle-mlp"


def test_command_context_reuses_an_oracle_backbone_whole(tiny, prompts, tmp_path):
    programs = [tiny.prompt_ids(p.text) for p in prompts]
    rows = {p.index: [i] for i, p in enumerate(prompts)}
    policy = build_policy(
        PolicySpec(
            stage="language",
            backbone=backbone_config("mlp", SMALL),
            model=ModelConfig(
                context="command",
                feedback=FeedbackConfig(rest=""),
                reader=ReaderConfig(hidden=16, anchors=0),
            ),
        ),
        obs_dim=5,
        engine=tiny,
        programs=programs,
        rows=rows,
    )
    assert policy.backbone.context_dim == 3
    oracle = build_policy(
        PolicySpec(
            stage="oracle",
            backbone=backbone_config("mlp", SMALL),
            model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
        ),
        obs_dim=5,
    )
    save_checkpoint(tmp_path / "oracle.pt", {"policy": oracle.state_dict()})
    skipped = init_weights_from(policy, tmp_path / "oracle.pt")
    assert not [k for k in skipped if k.startswith("backbone.")]
    assert all(torch.equal(v, policy.backbone.state_dict()[k])
               for k, v in oracle.backbone.state_dict().items())
    with pytest.raises(ValueError, match="model.context='nowhere' is invalid"):
        build_policy(
            PolicySpec(
                stage="language",
                backbone=backbone_config("mlp", SMALL),
                model=ModelConfig(
                    context="nowhere",
                    feedback=FeedbackConfig(rest=""),
                    reader=ReaderConfig(anchors=0),
                ),
            ),
            obs_dim=5,
            engine=tiny,
            programs=programs,
            rows=rows,
        )


def test_auxiliary_loss_trains_the_reader_and_g(tiny, prompts, tmp_path):
    policy = loop_policy(tiny, prompts, name="mlp")
    buffer, _, _ = collect(policy, prompts, tmp_path, beta=1.0, steps=20)
    plain = SliceLoss(policy=policy, slice_steps=20, a_max=5.0)(buffer[:])
    assert list(plain.keys()) == ["loss_bc"] and plain.batch_size == ()
    plain["loss_bc"].backward()
    assert all(p.grad is None for p in policy.reader.parameters())  # latent context: unused
    policy.zero_grad()
    aux = SliceLoss(policy=policy, slice_steps=20, a_max=5.0, aux_weight=1.0)(buffer[:])
    assert set(aux.keys()) == {"loss_bc", "loss_aux"}
    assert torch.equal(aux["loss_bc"], plain["loss_bc"])
    (aux["loss_bc"] + aux["loss_aux"]).backward()
    assert aux["loss_aux"] > 0 and all(p.grad.abs().sum() > 0 for p in policy.reader.parameters())
    assert policy.reasoner.goal.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="anchor reader"):
        SliceLoss(policy=policy, slice_steps=20, a_max=5.0, aux_weight=1.0, reader_kl_weight=1.0)
    policy.reader = CommandReader(embedding_dim=policy.reasoner.embedding_dim, hidden=16,
                                  anchors=8)
    squared = SliceLoss(policy=policy, slice_steps=20, a_max=5.0, aux_weight=1.0)(buffer[:])
    with_kl = SliceLoss(policy=policy, slice_steps=20, a_max=5.0, aux_weight=1.0,
                        reader_kl_weight=1.0)(buffer[:])
    # the anchor term adds to the squared error
    assert with_kl["loss_aux"] > squared["loss_aux"] > 0
    doubled = SliceLoss(policy=policy, slice_steps=20, a_max=5.0, aux_weight=2.0)(buffer[:])
    assert torch.allclose(doubled["loss_aux"], 2 * squared["loss_aux"])  # weighted
    oracle = build_policy(
        PolicySpec(
            stage="oracle",
            backbone=backbone_config("mlp", SMALL),
            model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
        ),
        obs_dim=5,
    )
    with pytest.raises(ValueError, match="CommandReader"):
        SliceLoss(policy=CompassPolicy(backbone=oracle.backbone, stage="oracle"), slice_steps=2,
                  a_max=5.0, aux_weight=1.0)


def test_the_slice_loss_reads_the_keys_set_keys_names(tiny, prompts, tmp_path):
    """SliceLoss is a torchrl LossModule: set_keys moves where it reads the batch, and the
    pipeline still gets every entry at the policy's own keys."""
    policy = loop_policy(tiny, prompts, name="mlp")
    buffer, _, _ = collect(policy, prompts, tmp_path, beta=1.0, steps=20)
    batch = buffer[:]
    loss = SliceLoss(policy=policy, slice_steps=20, a_max=5.0)
    assert isinstance(loss, LossModule) and loss.out_keys == ["loss_bc"]
    reference = loss(batch)["loss_bc"]
    moved = {"expert_action": (keys.AGENTS, "label"), "observation": (keys.AGENTS, "obs"),
             "feedback": (keys.AGENTS, "stored_f")}
    renamed = batch.clone()
    for name, key in moved.items():
        renamed.rename_key_(getattr(loss.default_keys(), name), key)
    with pytest.raises(KeyError):
        loss(renamed)
    loss.set_keys(**moved)
    assert set(moved.values()) <= set(loss.in_keys)
    assert torch.equal(loss(renamed)["loss_bc"], reference)
    assert (keys.AGENTS, "obs") in renamed.keys(include_nested=True)  # the batch is kept
    loss.set_keys(observation=None)
    assert loss.tensor_keys.observation == keys.OBSERVATION
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(velocity=keys.VELOCITY)


def test_the_trainer_sums_the_loss_entries_and_steps_alike_inside_ddp(tiny, prompts, tmp_path):
    """TBPTTTrainer.step minimises loss_bc + loss_aux and logs both; wrapped in DDP (here
    over a one-process gloo group: DDP's reducer runs the same) the step is the same."""
    policy, twin = loop_policy(tiny, prompts, name="mlp"), loop_policy(tiny, prompts, name="mlp")
    twin.load_state_dict(policy.state_dict())
    buffer, _, _ = collect(policy, prompts, tmp_path, beta=1.0, steps=20)
    batch = buffer[:]

    def trainer(p, wrap=None):
        return TBPTTTrainer(policy=p, optimizer=torch.optim.SGD(p.parameters(), lr=0.1),
                            scheduler=None, slice_steps=20, a_max=5.0, aux_weight=1.0,
                            wrap=wrap)

    plain = trainer(policy).step(batch.clone())
    assert set(plain) == {"loss", "loss_bc", "loss_aux", "grad_norm", "lr"}
    assert plain["loss"] == pytest.approx(plain["loss_bc"] + plain["loss_aux"])
    assert plain["loss_aux"] > 0
    off = TBPTTTrainer(policy=policy, optimizer=torch.optim.SGD(policy.parameters(), lr=0.0),
                       scheduler=None, slice_steps=20, a_max=5.0).step(batch.clone())
    assert off["loss_aux"] is None and off["loss"] == off["loss_bc"]
    dist.init_process_group("gloo", init_method=(tmp_path / "store").as_uri(), rank=0,
                            world_size=1)
    try:  # wrap_ddp wraps whenever the info says distributed
        ddp = trainer(twin, functools.partial(wrap_ddp, info=DistInfo(rank=0, world_size=2)))
        assert isinstance(ddp.model, DistributedDataParallel)
        wrapped = ddp.step(batch.clone())
    finally:
        dist.destroy_process_group()
    assert wrapped == pytest.approx(plain)
    for name, q in twin.named_parameters():
        assert torch.allclose(q, dict(policy.named_parameters())[name], atol=1e-6), name


@pytest.mark.parametrize("goal_tokens", [1, 3])
def test_reader_pretraining_fits_the_commands_and_classes_are_balanced(tiny, prompts,
                                                                       goal_tokens):
    balanced = balance_classes(prompts[:3])  # 2 plain + 1 hold -> 2 of each
    assert sorted(p.klass for p in balanced) == ["hold", "hold", "plain", "plain"]
    programs = [tiny.prompt_ids(p.text) for p in prompts]
    rows = {p.index: [i] for i, p in enumerate(prompts)}
    policy = build_policy(
        PolicySpec(
            stage="language",
            backbone=backbone_config("mlp", SMALL),
            model=ModelConfig(
                context="command",
                goal=GoalConfig(tokens=goal_tokens),
                feedback=FeedbackConfig(rest=""),
                reader=ReaderConfig(anchors=0),
            ),
        ),
        obs_dim=5,
        engine=tiny,
        programs=programs,
        rows=rows,
    )
    before = [q.detach().clone() for q in policy.reasoner.parameters()]
    seen = []
    losses = pretrain_reader(policy, prompts, steps=100, lr=3e-3, batch=4, on_step=seen.append)
    assert len(losses) == 100 and sum(losses[-10:]) / 10 < 0.3 * sum(losses[:5]) / 5
    # every goal token learns (g, and the goal prefix where there is one)
    assert len(before) == min(goal_tokens, 2)
    assert all(not torch.equal(b, q) for b, q in zip(before, policy.reasoner.parameters()))
    assert seen == list(range(1, 101))
    # the fit's final loss is its last steps' mean; a fit ending above the limit is warned of
    final = reader_fit_loss(losses)
    assert final == pytest.approx(sum(losses[-FIT_WINDOW:]) / FIT_WINDOW) and final < losses[0]
    assert reader_fit_warning(losses, limit=2 * final) is None
    warning = reader_fit_warning(losses, limit=final / 2)
    assert "pretrain.steps" in warning and f"{final:.4f}" in warning
    assert "\n" not in warning


def test_z_statistics_come_from_the_training_programs_alone(tiny32, prompts):
    """Programs loaded only to test on (here the last prompt's two traces) shape no
    standardisation statistic."""
    policy = loop_policy(tiny32, prompts)
    train, test = prompts[:-1], prompts[-1:]
    calibrate_reasoner(policy, train)
    f = policy.rest_feedback(torch.zeros(()), (2 * len(prompts),))
    with torch.no_grad():
        policy.reasoner.reset_standardisation()
        raw = policy.reasoner.step(f, torch.arange(2 * len(prompts)))
    policy.reasoner.calibrate(raw[: 2 * len(train)])
    from_train = policy.reasoner.z_mean.clone()
    calibrate_reasoner(policy, train)
    torch.testing.assert_close(policy.reasoner.z_mean, from_train)
    calibrate_reasoner(policy)  # every loaded program, the test prompt's included
    assert not torch.allclose(policy.reasoner.z_mean, from_train)
    with pytest.raises(ValueError, match="no prompts"):
        calibrate_reasoner(policy, [])


def loop_backbone_of_width(width):
    from compass_rl.modules import backbone_config, make_backbone

    return make_backbone(backbone_config("mlp", SMALL), context_dim=width, obs_dim=5)


def test_a_silent_feedback_adapter_starts_at_zero_and_still_learns():
    from compass_rl.modules import FeedbackAdapter

    psi = FeedbackAdapter(in_features=8, embedding_dim=16, token_norm=2.0, hidden=8)
    psi.start_silent()
    f = psi.adapt(torch.randn(5, 8))
    assert torch.equal(f, torch.zeros_like(f))
    (psi.adapt(torch.randn(5, 8)) * torch.randn(5, 16)).sum().backward()
    assert psi.net[-1].weight.grad.abs().sum() > 0


def test_feedback_rests_at_a_token_through_both_stages(tiny, prompts):
    """f = rest + ψ(π); an episode's first step and the language stage read f = rest."""
    rest = tiny.token_embedding(".")
    assert rest.shape == (tiny.hidden_size,) and rest.norm() > 0
    programs = [tiny.prompt_ids(p.text) for p in prompts]
    rows = {p.index: [i] for i, p in enumerate(prompts)}
    env = make_env(config=EnvConfig(n_agents=6, batch_size=1),
                   schedule=make_schedule(command="go east"))
    for stage in ("language", "loop"):
        policy = build_policy(
            PolicySpec(
                stage=stage,
                backbone=backbone_config("mlp", SMALL),
                model=ModelConfig(
                    feedback=FeedbackConfig(rest="."), reader=ReaderConfig(anchors=0)
                ),
            ),
            obs_dim=5,
            engine=tiny,
            programs=programs,
            rows=rows,
        )
        assert torch.equal(policy.feedback.rest, rest)
        policy.feedback.start_silent()
        assert torch.allclose(policy.feedback.adapt(torch.randn(3, 32)), rest.expand(3, -1))
        td = env.reset()
        td[keys.PROMPT_INDEX] = torch.full((1, 6), prompts[0].index)
        out = policy(td)
        assert torch.allclose(out[REC_FEEDBACK], rest.expand(1, 6, -1))
    with pytest.raises(ValueError, match="has no token"):
        tiny.token_embedding("")
