"""LMReasoner and FeedbackAdapter: cached step = full program, gradients, frozen LM.

float32 is the reference (cached step = full program to 1e-4). In bfloat16 the cached step
and the full program round differently, so they agree to the stated tolerance of
:data:`compass_rl.precision.BF16_STEP_COSINE` / ``BF16_STEP_REL``.
"""

import dataclasses

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from compass_rl.language.engines import engine_config, make_engine
from compass_rl.keys import FEEDBACK, PI, PROGRAM_INDEX, Z
from compass_rl.modules.feedback import FeedbackAdapter
from compass_rl.modules.reasoner import LMReasoner, unique_programs
from compass_rl.precision import BF16_STEP_COSINE, BF16_STEP_REL
from compass_rl.config import FeedbackConfig, GoalConfig, ModelConfig, ReaderConfig
from compass_rl.modules.registry import backbone_config
from compass_rl.policies import PolicySpec


def tiny_engine(dtype="float32", **changes):
    return make_engine(dataclasses.replace(engine_config("tiny"), dtype=dtype, **changes))


@pytest.fixture(scope="module")
def tiny():
    return tiny_engine()


def _sliding(engine, window=8):
    engine.model.config.sliding_window = window
    engine.model.config.layer_types = ["sliding_attention"] * engine.num_layers
    engine.model.model.has_sliding_layers = True
    for layer in engine.model.model.layers:
        layer.self_attn.sliding_window = window
    return engine


def assert_step_matches(z, reference, dtype):
    """The cached step equals the full program: to 1e-4 in float32, to the bf16 tolerance."""
    if dtype == "float32":
        assert torch.allclose(z, reference, atol=1e-4)
        return
    cos = torch.nn.functional.cosine_similarity(z, reference, dim=-1)
    assert cos.min() >= BF16_STEP_COSINE
    assert (z - reference).abs().max() <= BF16_STEP_REL * reference.abs().max()


def _programs(engine, n, *, seed=0):
    gen = torch.Generator().manual_seed(seed)
    prompts = ["go east", "the opposite of South", "stop"]
    return [engine.prompt_ids(prompts[k % 3])
            + torch.randint(250, (int(torch.randint(0, 30, (1,), generator=gen)),),
                            generator=gen).tolist() for k in range(n)]


def _feedback(engine, rows, seed=1):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(rows, engine.hidden_size, generator=gen) * 0.2


@pytest.mark.parametrize("grad", [True, False], ids=["explicit", "fused"])
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("pattern", ["own", "shared_one", "mixed", "uneven"])
def test_cached_step_equals_full_forward(pattern, dtype, grad, monkeypatch):
    # with gradients the step forms its scores explicitly; without (flights) the prefix
    # runs in the fused flash kernel (forced here for every layout) and is merged through
    # its log-sum-exp
    from compass_rl.language import prefix_attention

    monkeypatch.setattr(prefix_attention, "FUSED_KEY_RATIO", math.inf)
    torch.set_grad_enabled(grad)
    try:
        _check_cached_step(pattern, dtype)
    finally:
        torch.set_grad_enabled(True)


def _check_cached_step(pattern, dtype):
    tiny = tiny_engine(dtype)
    assert tiny.dtype == getattr(torch, dtype)
    reasoner = LMReasoner(engine=tiny)
    programs = _programs(tiny, 5)
    if pattern == "own":
        index = torch.arange(5)
    elif pattern == "shared_one":
        programs, index = programs[:1], torch.zeros(7, dtype=torch.long)
    elif pattern == "mixed":  # grouped: robots of one program share its stored row
        index = torch.tensor([4, 0, 0, 2, 1, 4, 3, 3])
    else:  # too uneven to group: each robot gathers its program's row
        index = torch.tensor([0] * 9 + [1, 2, 3, 4])
    reasoner.set_programs(programs)
    f = _feedback(tiny, index.numel())
    z = reasoner.step(f, index)
    reference = reasoner.full_forward(f, [programs[i] for i in index])
    assert_step_matches(z, reference, dtype)


def test_grouped_and_gathered_layouts_agree(tiny):
    from compass_rl.language import prefix_attention

    reasoner = LMReasoner(engine=tiny)
    reasoner.set_programs(_programs(tiny, 3))
    index = torch.tensor([0, 0, 1, 2, 2, 2])
    f = _feedback(tiny, index.numel())
    grouped = reasoner.step(f, index)
    limit = prefix_attention.MAX_PADDING
    try:
        prefix_attention.MAX_PADDING = 0.0  # never group
        gathered = reasoner.step(f, index)
    finally:
        prefix_attention.MAX_PADDING = limit
    assert torch.allclose(grouped, gathered, atol=1e-5)


def test_sliding_window_engines_match_the_full_program():
    # Gemma-style models pass a sliding window to attention: prefix keys further back than
    # the window are masked in the cached step exactly as in the full program.
    engine = _sliding(tiny_engine())
    reasoner = LMReasoner(engine=engine)
    programs = _programs(engine, 3)
    reasoner.set_programs(programs)
    f = _feedback(engine, 3)
    reference = reasoner.full_forward(f, programs)
    from compass_rl.language import prefix_attention

    limit, prefix_attention.FUSED_KEY_RATIO = prefix_attention.FUSED_KEY_RATIO, math.inf
    try:
        for grad in (True, False):  # explicit scores, and the fused kernel
            with torch.set_grad_enabled(grad):
                z = reasoner.step(f, torch.arange(3))
            assert torch.allclose(z, reference, atol=1e-4)
    finally:
        prefix_attention.FUSED_KEY_RATIO = limit


def test_fused_and_explicit_attention_agree_on_many_programs(tiny, monkeypatch):
    from compass_rl.language import prefix_attention

    monkeypatch.setattr(prefix_attention, "FUSED_KEY_RATIO", math.inf)
    reasoner = LMReasoner(engine=tiny)
    programs = _programs(tiny, 6)
    reasoner.set_programs(programs)
    index = torch.tensor([5, 0, 0, 2, 1, 4, 3, 3, 0, 2])
    f = _feedback(tiny, index.numel())
    explicit = reasoner.step(f, index)
    assert explicit.requires_grad
    with torch.no_grad():
        fused = reasoner.step(f, index)
    assert torch.allclose(fused, explicit.detach(), atol=1e-5)


def test_equivalence_holds_at_every_depth():
    for ell in (1, 3):
        engine = tiny_engine(ell=ell)
        reasoner = LMReasoner(engine=engine)
        programs = _programs(engine, 3)
        reasoner.set_programs(programs)
        f = _feedback(engine, 3)
        assert torch.allclose(reasoner.step(f, torch.arange(3)),
                              reasoner.full_forward(f, programs), atol=1e-4)


def test_state_depends_on_program_and_feedback(tiny):
    reasoner = LMReasoner(engine=tiny)
    reasoner.set_programs(_programs(tiny, 2))
    f = _feedback(tiny, 1).expand(2, -1)
    z = reasoner.step(f, torch.arange(2))
    assert not torch.allclose(z[0], z[1], atol=1e-3)
    z_other = reasoner.step(f + 1.0, torch.arange(2))
    assert not torch.allclose(z, z_other, atol=1e-3)


@pytest.mark.parametrize("grad", [True, False], ids=["train", "execute"])
@pytest.mark.parametrize("index", [[0, 1, 2], [2, 2, 0, 1]], ids=["own", "gathered"])
def test_prefix_is_not_mutated_across_steps(tiny, grad, index):
    reasoner = LMReasoner(engine=tiny)
    reasoner.set_programs(_programs(tiny, 3))
    before = [k.clone() for k in (*reasoner.prefix.keys, *reasoner.prefix.values)]
    shapes = [k.shape for k in reasoner.prefix.keys]
    index = torch.tensor(index)
    f = _feedback(tiny, index.numel())
    with torch.set_grad_enabled(grad):
        first = reasoner.step(f, index)
        for _ in range(3):
            again = reasoner.step(f * 2, index)
        again = reasoner.step(f, index)
    assert torch.equal(first, again)
    assert [k.shape for k in reasoner.prefix.keys] == shapes
    after = [*reasoner.prefix.keys, *reasoner.prefix.values]
    assert all(torch.equal(a, b) for a, b in zip(before, after))


def test_backward_after_several_steps(tiny):
    # TBPTT runs several reasoning steps before one backward: no step may overwrite a
    # buffer an earlier step's graph still needs.
    reasoner = LMReasoner(engine=tiny)
    reasoner.set_programs(_programs(tiny, 3))
    f = _feedback(tiny, 3).requires_grad_(True)
    total = sum(reasoner.step(f * (k + 1), torch.arange(3)).square().sum() for k in range(3))
    total.backward()
    assert f.grad.isfinite().all() and f.grad.abs().sum() > 0


def test_gradients_reach_goal_and_feedback_not_the_lm(tiny):
    reasoner = LMReasoner(engine=tiny)
    reasoner.set_programs(_programs(tiny, 2))
    f = _feedback(tiny, 4).requires_grad_(True)
    reasoner.step(f, torch.tensor([0, 1, 1, 0])).square().sum().backward()
    assert f.grad is not None and f.grad.abs().sum() > 0
    assert reasoner.goal.grad is not None and reasoner.goal.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in tiny.model.parameters())
    # Only the goal token is ours; the LM stays out of state_dict (small checkpoints).
    assert [n for n, _ in reasoner.named_parameters()] == ["goal"]
    assert set(reasoner.state_dict()) == {"goal", "z_mean", "z_std"}


@pytest.mark.parametrize("grad", [True, False], ids=["explicit", "fused"])
def test_more_goal_tokens_match_the_full_program_and_learn(tiny, grad, monkeypatch):
    from compass_rl.language import prefix_attention

    monkeypatch.setattr(prefix_attention, "FUSED_KEY_RATIO", math.inf)
    reasoner = LMReasoner(engine=tiny, goal_tokens=3)
    # g is the paper's g of this seed; two more learned tokens sit between f and g
    assert torch.equal(reasoner.goal, LMReasoner(engine=tiny).goal)
    assert reasoner.goal_prefix.shape == (2, tiny.hidden_size) and reasoner.loop_tokens == 4
    assert set(reasoner.state_dict()) == {"goal", "goal_prefix", "z_mean", "z_std"}
    programs = _programs(tiny, 5)
    reasoner.set_programs(programs)
    index = torch.tensor([4, 0, 0, 2, 1, 4, 3, 3])
    f = _feedback(tiny, index.numel())
    with torch.set_grad_enabled(grad):
        z = reasoner.step(f, index)
        assert_step_matches(z, reasoner.full_forward(f, [programs[i] for i in index]),
                            "float32")
    # the extra tokens change what z reads
    assert not torch.allclose(z, LMReasoner(engine=tiny).step(f, index, reasoner.prefix))
    if grad:
        z.square().sum().backward()
        assert reasoner.goal_prefix.grad.abs().sum() > 0 and reasoner.goal.grad.abs().sum() > 0


def test_goal_token_starts_on_the_token_scale(tiny):
    reasoner = LMReasoner(engine=tiny)
    assert reasoner.goal.norm().item() == pytest.approx(tiny.embedding_norm(), rel=1e-4)


def test_goal_init_starts_g_at_a_token_and_refuses_another_shape(tiny):
    from compass_rl.policies import build_policy

    token = tiny.token_embedding(" toward")
    reasoner = LMReasoner(engine=tiny, seed=3, goal_init=token)
    assert torch.equal(reasoner.goal.detach(), token)
    other = LMReasoner(engine=tiny, seed=4, goal_init=token)
    assert torch.equal(other.goal.detach(), reasoner.goal.detach())  # the seed no longer draws g
    with pytest.raises(ValueError, match=r"give one token's embedding, shape \(64,\)"):
        LMReasoner(engine=tiny, goal_init=token[:10])
    programs = _programs(tiny, 2)
    policy = build_policy(
        PolicySpec(
            stage="language",
            backbone=backbone_config("mast", {"hidden": 32, "layers": 1}),
            model=ModelConfig(
                goal=GoalConfig(init=" toward"),
                feedback=FeedbackConfig(rest=""),
                reader=ReaderConfig(anchors=0),
            ),
        ),
        obs_dim=6,
        engine=tiny,
        programs=programs,
        rows={0: [0], 1: [1]},
    )
    assert torch.equal(policy.reasoner.goal.detach(), token)


def test_calibrate_standardises_per_dimension(tiny):
    reasoner = LMReasoner(engine=tiny)
    programs = _programs(tiny, 6)
    reasoner.set_programs(programs)
    f = _feedback(tiny, 6)
    raw = reasoner.step(f, torch.arange(6)).detach()
    reasoner.calibrate(raw)
    z = reasoner.step(f, torch.arange(6))
    assert torch.allclose(z.mean(0), torch.zeros(tiny.hidden_size), atol=1e-4)
    assert torch.allclose(z.std(0), torch.ones(tiny.hidden_size), atol=1e-3)
    with pytest.raises(ValueError, match="calibrate needs raw states"):
        reasoner.calibrate(raw[:1])


def test_unique_programs_dedups_in_order():
    programs, index = unique_programs([[1, 2], [3], [1, 2], [3], [4]])
    assert programs == [[1, 2], [3], [4]]
    assert index.tolist() == [0, 1, 0, 1, 2]


def test_pipeline_psi_then_reasoner_in_tensordict_sequential(tiny):
    reasoner = LMReasoner(engine=tiny)
    programs, index = unique_programs(_programs(tiny, 3) * 2)
    reasoner.set_programs(programs)
    psi = FeedbackAdapter(in_features=32, embedding_dim=tiny.hidden_size,
                          token_norm=tiny.embedding_norm())
    loop = TensorDictSequential(psi, reasoner)
    td = TensorDict({"agents": {"pi": torch.randn(2, 3, 32),
                                "program_index": index.reshape(2, 3)}}, batch_size=[2])
    out = loop(td)
    assert out[Z].shape == (2, 3, tiny.hidden_size)
    assert out[FEEDBACK].shape == (2, 3, tiny.hidden_size)
    out[Z].sum().backward()
    assert all(p.grad is not None for p in psi.parameters())
    assert set(loop.in_keys) == {PI, PROGRAM_INDEX}


def test_feedback_norm_is_on_the_lm_token_scale():
    psi = FeedbackAdapter(in_features=256, embedding_dim=576, token_norm=3.2)
    norms = psi.adapt(torch.randn(512, 256) * 7.0).norm(dim=-1)
    assert norms.mean().item() == pytest.approx(3.2, rel=0.1)


@pytest.mark.parametrize("kwargs, message", [
    ({"in_features": 0}, "in_features=0"),
    ({"token_norm": 0.0}, "token_norm"),
    ({"hidden": 2.5}, "hidden"),
])
def test_feedback_adapter_bad_arguments(kwargs, message):
    args = {"in_features": 8, "embedding_dim": 16, "token_norm": 1.0, **kwargs}
    with pytest.raises(ValueError, match=message):
        FeedbackAdapter(**args)


def test_reasoner_bad_input(tiny):
    reasoner = LMReasoner(engine=tiny)
    with pytest.raises(RuntimeError, match="set_programs"):
        reasoner.step(torch.zeros(1, tiny.hidden_size), torch.zeros(1, dtype=torch.long))
    reasoner.set_programs(_programs(tiny, 2))
    with pytest.raises(ValueError, match=r"expected \(3, 64\).*'tiny'"):
        reasoner.step(torch.zeros(3, 32), torch.zeros(3, dtype=torch.long))
    with pytest.raises(IndexError, match=r"\[0, 2\)"):
        reasoner.step(torch.zeros(1, 64), torch.tensor([2]))
    with pytest.raises(ValueError, match="program 0 is empty"):
        reasoner.set_programs([[]])
    with pytest.raises(TypeError, match="make_engine"):
        LMReasoner(engine="tiny")
    for bad in (0, True, 1.5):
        with pytest.raises(ValueError, match=f"goal_tokens={bad!r} is invalid"):
            LMReasoner(engine=tiny, goal_tokens=bad)


def test_fused_kernel_runs_only_where_robots_share_programs(tiny):
    from compass_rl.language.prefix_attention import PrefixGroups

    reasoner = LMReasoner(engine=tiny)
    reasoner.set_programs(_programs(tiny, 4))
    prefix = reasoner.prefix
    T = prefix.mask.shape[-1]

    def pays(index, grad=False):
        groups = PrefixGroups.build(keys=prefix.keys, values=prefix.values, mask=prefix.mask,
                                    lengths=prefix.lengths, index=index)
        q = torch.zeros(index.numel(), 4, 2, 8, requires_grad=grad)
        with torch.set_grad_enabled(grad):
            return groups._fused_pays(q, q, q, T)

    shared = torch.zeros(T, dtype=torch.long)  # T robots on one program: T <= 2 T rows
    assert pays(shared) and not pays(shared, grad=True)
    assert not pays(torch.arange(4))  # a program per robot



@pytest.mark.parametrize("goal_tokens", [1, 3])
@pytest.mark.parametrize("grad", [True, False], ids=["explicit", "fused"])
@pytest.mark.parametrize("layout", ["own", "mixed", "sliding"])
def test_step_at_rest_equals_the_two_token_step_and_the_full_program(goal_tokens, grad, layout,
                                                                     monkeypatch):
    # f's keys and values are kept per program and only the goal tokens run: the same z
    # as running f with them, and the same gradient to g
    from compass_rl.language import prefix_attention

    monkeypatch.setattr(prefix_attention, "FUSED_KEY_RATIO", math.inf)
    engine = _sliding(tiny_engine()) if layout == "sliding" else tiny_engine()
    reasoner = LMReasoner(engine=engine, goal_tokens=goal_tokens)
    programs = _programs(engine, 5)
    reasoner.set_programs(programs)
    index = torch.arange(5) if layout != "mixed" else torch.tensor([[4, 0, 0, 2], [1, 4, 3, 3]])
    rest = _feedback(engine, 1)[0]
    with torch.set_grad_enabled(grad):
        kept = reasoner.step_at_rest(rest, index)
        pair = reasoner.step(rest.expand(*index.shape, -1), index)
    assert kept.shape == (*index.shape, engine.hidden_size)
    torch.testing.assert_close(kept, pair, atol=1e-5, rtol=1e-5)
    full = reasoner.full_forward(rest.expand(index.numel(), -1),
                                 [programs[i] for i in index.reshape(-1)])
    torch.testing.assert_close(kept.reshape(-1, engine.hidden_size), full, atol=1e-4, rtol=1e-4)
    if grad:
        params = [p for p in (reasoner.goal, reasoner.goal_prefix) if p is not None]
        g_kept = torch.autograd.grad(kept.square().sum(), params)
        g_pair = torch.autograd.grad(pair.square().sum(), params)
        for a, b in zip(g_kept, g_pair):
            assert (a - b).abs().max() <= 1e-3 * b.abs().max()


def test_step_at_rest_keeps_f_until_rest_or_the_program_changes(tiny):
    # the kept keys belong to one rest token and one stored program: a new rest recomputes
    # them, and so does a program that was evicted and encoded again into the slot
    programs = _programs(tiny, 6)
    reasoner = LMReasoner(engine=tiny)
    probe = LMReasoner(engine=tiny)
    probe.set_programs(programs[:1])
    slot = probe.prefix.nbytes * max(len(p) for p in programs) // len(programs[0])
    reasoner.set_programs(programs, budget_bytes=2 * slot + slot // 2)  # two slots
    rest, other = _feedback(tiny, 2)
    for read, f in (([0, 1], rest), ([0, 1], other), ([2, 3], other), ([0], other),
                    ([0, 1], rest)):
        index = torch.tensor(read)
        kept = reasoner.step_at_rest(f, index)
        pair = reasoner.step(f.expand(len(read), -1), index)
        torch.testing.assert_close(kept, pair, atol=1e-5, rtol=1e-5)
    assert reasoner.cache.encoded > 4  # slots were refilled along the way
    with pytest.raises(ValueError, match="one feedback token"):
        reasoner.step_at_rest(torch.zeros(3, tiny.hidden_size), torch.arange(3))
    with pytest.raises(IndexError, match="program_index"):
        reasoner.step_at_rest(rest, torch.tensor([6]))


def test_kept_rest_keys_do_not_depend_on_which_step_reads_a_program_first(tiny):
    # every stored program's f is kept in fixed chunks at the first step at rest, so a run
    # resumed mid-way (reading programs in another order) computes the same z bit for bit
    programs = _programs(tiny, 9)
    rest = _feedback(tiny, 1)[0]
    first, second = LMReasoner(engine=tiny), LMReasoner(engine=tiny)
    first.set_programs(programs)
    second.set_programs(programs)
    first.step_at_rest(rest, torch.tensor([7]))
    index = torch.arange(9)
    assert torch.equal(first.step_at_rest(rest, index), second.step_at_rest(rest, index))
    assert bool(second.cache.rest_ready.all())
