"""The deep goal token (``model.goal.deep``): g's learned vector per LM layer.

It starts as the paper's g, the cached step still equals the full program, the programs'
stored keys and values are untouched, and the layer vectors alone fit z to a target.
"""

import dataclasses

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from compass_rl.policies import PolicySpec
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.modules.reasoner import LMReasoner
from compass_rl.training.runs import run_fingerprint
from tests.test_configs import CONFIG
from tests.test_reasoner import _feedback, _programs, assert_step_matches


@pytest.fixture(scope="module")
def tiny():
    """The tiny engine in float32 (``auto`` is bf16 on a CPU with bf16 units), as the step's
    float32 tolerance needs."""
    return make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))


def _deep(engine, programs, *, scale=0.0):
    reasoner = LMReasoner(engine=engine, deep_goal=True)
    reasoner.set_programs(programs)
    with torch.no_grad():
        reasoner.goal_layers.normal_(generator=torch.Generator().manual_seed(5)).mul_(scale)
    return reasoner


def test_deep_goal_starts_as_the_paper_g(tiny):
    programs = _programs(tiny, 4)
    paper = LMReasoner(engine=tiny)
    paper.set_programs(programs)
    deep = _deep(tiny, programs)
    assert deep.goal_layers.shape == (tiny.ell - 1, tiny.hidden_size)
    assert set(deep.state_dict()) == {"goal", "goal_layers", "z_mean", "z_std"}
    assert torch.equal(deep.goal, paper.goal)
    index, f = torch.tensor([3, 0, 1, 1, 2]), _feedback(tiny, 5)
    assert torch.equal(deep.step(f, index), paper.step(f, index))


def test_deep_goal_step_equals_the_full_program_and_keeps_the_cache(tiny):
    programs = _programs(tiny, 5)
    deep = _deep(tiny, programs, scale=1.0)
    keys = [k.clone() for k in deep.prefix.keys]
    index = torch.tensor([4, 0, 0, 2, 1, 4, 3, 3])
    f = _feedback(tiny, index.numel())
    z = deep.step(f, index)
    assert_step_matches(z, deep.full_forward(f, [programs[i] for i in index]), "float32")
    paper = LMReasoner(engine=tiny)
    assert (z - paper.step(f, index, deep.prefix)).abs().max() > 0.1  # the vectors act
    rest = torch.zeros(tiny.hidden_size)
    assert torch.allclose(deep.step_at_rest(rest, index),
                          deep.step(rest.expand(index.numel(), -1), index), atol=1e-5)
    assert all(torch.equal(a, b) for a, b in zip(keys, deep.prefix.keys))
    # outside a latent step the hooked LM is the LM: a program encoded now reads as before
    again = LMReasoner(engine=tiny)
    again.set_programs(programs)
    assert all(torch.equal(a, b) for a, b in zip(keys, again.prefix.keys))


def test_the_layer_vectors_alone_fit_z_to_a_target(tiny):
    """g frozen at its start: 60 Adam steps on the layer vectors cut the squared distance
    of three programs' z to fixed targets by more than half."""
    programs = _programs(tiny, 3)
    deep = _deep(tiny, programs)
    deep.goal.requires_grad_(False)
    index, rest = torch.arange(3), torch.zeros(tiny.hidden_size)
    target = torch.randn(3, tiny.hidden_size, generator=torch.Generator().manual_seed(2))
    optimizer = torch.optim.Adam([deep.goal_layers], lr=0.05)
    losses = []
    for _ in range(60):
        loss = (deep.step_at_rest(rest, index) - target).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses[::10]


def test_deep_goal_refuses_a_non_boolean_and_a_one_layer_read(tiny):
    with pytest.raises(ValueError, match="set model.goal.deep to true or false"):
        LMReasoner(engine=tiny, deep_goal="yes")
    shallow = make_engine(dataclasses.replace(engine_config("tiny"), ell=1))
    with pytest.raises(ValueError, match="at least 2 layers"):
        LMReasoner(engine=shallow, deep_goal=True)


def test_a_deep_goal_run_names_it_in_its_fingerprint_and_checkpoint_config():
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        paper = compose(config_name="dagger_bc", overrides=["stage=language", "model=paper"])
        deep = compose(config_name="dagger_bc", overrides=["stage=language"])
    assert "deep_goal" not in run_fingerprint(paper, world_size=1)  # old runs still resume
    assert run_fingerprint(deep, world_size=1)["deep_goal"] is True
    saved = OmegaConf.to_container(deep, resolve=True)
    assert PolicySpec.from_config(saved).model.goal.deep is True
    del saved["model"]["goal"]["deep"]
    assert PolicySpec.from_config(saved).model.goal.deep is False
