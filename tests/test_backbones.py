"""Backbone properties, parametrised over the registry: a new backbone is tested for free."""

import dataclasses
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict

from compass_rl.keys import ACTION, PI
from compass_rl.modules import (BACKBONES, DecentralizedExecutor, FeedbackAdapter, MastConfig,
                                MASTPolicy, backbone_config, make_backbone)
from compass_rl.modules.mast import Rotary2D

ROOT = Path(__file__).resolve().parents[1]
BACKBONE_YAMLS = ROOT / "recipes" / "config" / "backbone"
CTX, OBS = 12, 5


def small(name, **overrides):
    """A narrow, 2-layer version of backbone ``name`` (fast; 2 hops)."""
    settings = {"hidden": 32, "layers": 2, **({"heads": 2} if name == "mast" else {}), **overrides}
    return make_backbone(backbone_config(name, settings), context_dim=CTX, obs_dim=OBS)


def fleet(n, *, spread=None, batch=1, seed=0):
    gen = torch.Generator().manual_seed(seed)
    spread = spread or (n / 0.25 / torch.pi) ** 0.5  # the paper's density
    angle = torch.rand(batch, n, generator=gen) * 2 * torch.pi
    radius = spread * torch.rand(batch, n, generator=gen).sqrt()
    pos = torch.stack([radius * angle.cos(), radius * angle.sin()], dim=-1)
    return TensorDict({"agents": {"context": torch.randn(batch, n, CTX, generator=gen),
                                  "observation": torch.randn(batch, n, OBS, generator=gen),
                                  "position": pos}}, batch_size=[batch])


def actions(bb, td):
    return bb(td.clone())[ACTION]


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_outputs_pi_and_action(name):
    bb = small(name)
    out = bb(fleet(20, batch=3))
    assert out[PI].shape == (3, 20, 32) and out[ACTION].shape == (3, 20, 2)
    assert out[ACTION].isfinite().all()


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_permutation_equivariance(name):
    bb, td = small(name), fleet(40)
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(1))
    permuted = td.clone()
    for key in ("context", "observation", "position"):
        permuted["agents", key] = td["agents", key][:, perm]
    assert torch.allclose(actions(bb, td)[:, perm], actions(bb, permuted), atol=1e-5)


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_translation_invariance(name):
    bb, td = small(name), fleet(40)
    shifted = td.clone()
    shifted["agents", "position"] = td["agents", "position"] + torch.tensor([137.0, -52.0])
    assert torch.allclose(actions(bb, td), actions(bb, shifted), atol=1e-5)


def _chain(n=8, spacing=3.0):
    """Robots on a line 3 m apart: with r_c = 4 m robot i hears i-1, i and i+1 only."""
    td = fleet(n)
    td["agents", "position"] = torch.stack([torch.arange(n) * spacing, torch.zeros(n)], -1)[None]
    return td


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_locality(name):
    bb, td = small(name), _chain()  # 2 layers: robot 0 sees robots 0, 1, 2
    base = actions(bb, td)
    far = td.clone()
    far["agents", "context"][:, 3:] += 5.0  # more than 2 hops from robot 0
    assert torch.equal(actions(bb, far)[:, 0], base[:, 0])
    near = td.clone()
    near["agents", "context"][:, 2] += 5.0  # 2 hops away
    changed = not torch.allclose(actions(bb, near)[:, 0], base[:, 0], atol=1e-6)
    assert changed == (bb.communicates and bb.config.r_c > 0)


def test_no_communication_ablation_is_mast_with_zero_radius():
    bb, td = small("mast", r_c=0.0), _chain()
    base = actions(bb, td)
    other = td.clone()
    other["agents", "context"][:, 1:] += 5.0
    assert torch.equal(actions(bb, other)[:, 0], base[:, 0])


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_weights_run_at_any_n(name):
    bb = small(name)  # built once
    small_out, large_out = actions(bb, fleet(8)), actions(bb, fleet(1024))
    assert small_out.shape == (1, 8, 2) and large_out.shape == (1, 1024, 2)
    assert bb.neighbor_path(1024) == "block" and bb.neighbor_path(8) == "dense"
    assert large_out.isfinite().all()


@pytest.mark.parametrize("name", sorted(BACKBONES))
@pytest.mark.parametrize("r_c", [4.0, 0.0])
def test_dense_and_sparse_paths_agree(name, r_c):
    if r_c > 0 and BACKBONES[name].__dataclass_fields__["r_c"].default == 0:
        pytest.skip(f"the {name} ablation fixes r_c = 0")
    td = fleet(300, batch=2)
    dense = actions(small(name, neighbor_mode="dense", r_c=r_c), td)
    for mode in ("sparse", "block"):
        assert torch.allclose(dense, actions(small(name, neighbor_mode=mode, r_c=r_c), td),
                              atol=1e-5), mode


def test_neighbour_cap_keeps_the_nearest_on_every_path():
    td = fleet(200, spread=6.0)  # crowded: many robots have more than 8 neighbours
    dense = actions(small("mast", neighbor_mode="dense", max_neighbors=8), td)
    sparse = actions(small("mast", neighbor_mode="sparse", max_neighbors=8), td)
    block = actions(small("mast", neighbor_mode="block", max_neighbors=8), td)
    uncapped = actions(small("mast", neighbor_mode="sparse", max_neighbors=64), td)
    assert torch.allclose(dense, sparse, atol=1e-5)
    assert torch.allclose(dense, block, atol=1e-5)
    assert not torch.allclose(sparse, uncapped, atol=1e-4)


def test_block_path_gradients_match_the_dense_path():
    td = fleet(120, batch=2)
    grads = {}
    for mode in ("dense", "block"):
        bb = small("mast", neighbor_mode=mode)
        bb(td.clone())[ACTION].square().sum().backward()
        grads[mode] = torch.cat([p.grad.flatten() for p in bb.parameters()])
    assert torch.allclose(grads["dense"], grads["block"], atol=1e-4)


def test_cell_blocks_hold_every_neighbour_once():
    from compass_rl.graph import CellBlocks

    pos = fleet(300, batch=2, seed=3)["agents", "position"]
    blocks = CellBlocks.build(pos, 4.0, size=16)
    flat = pos.reshape(-1, 2)
    fleet_of = torch.arange(flat.shape[0]) // pos.shape[1]
    assert torch.equal(blocks.query[blocks.query_valid].sort().values, torch.arange(600))
    assert torch.equal(blocks.unblock(blocks.query), torch.arange(600))
    for b in range(blocks.query.shape[0]):
        keys = blocks.key[b][blocks.key_valid[b]]
        assert keys.unique().numel() == keys.numel()  # no robot twice
        for i in blocks.query[b][blocks.query_valid[b]]:
            near = ((flat - flat[i]).norm(dim=-1) <= 4.0) & (fleet_of == fleet_of[i])
            assert set(near.nonzero().flatten().tolist()) <= set(keys.tolist())


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_decentralised_execution_equals_the_batched_pass(name):
    bb, td = small(name), fleet(48, batch=2)
    batched = bb(td.clone())
    robot_by_robot = DecentralizedExecutor(bb)(td.clone())
    assert torch.allclose(robot_by_robot[ACTION], batched[ACTION], atol=1e-5)
    assert torch.allclose(robot_by_robot[PI], batched[PI], atol=1e-5)


def test_paper_mast_shape_and_rotary_layout():
    bb = make_backbone(MastConfig(), context_dim=576, obs_dim=OBS)
    assert isinstance(bb, MASTPolicy) and len(bb.blocks) == 4
    assert bb.blocks[0].rotary is not None and all(b.rotary is None for b in bb.blocks[1:])
    assert bb.blocks[0].heads == 8 and bb.blocks[0].head_dim == 32
    rot = bb.blocks[0].rotary
    # Every head holds pairs of both axes; the 64 frequencies are each used once per axis.
    assert all(set(rot.axis[h].tolist()) == {0, 1} for h in range(8))
    for axis in (0, 1):
        used = sorted(rot.omega[rot.axis == axis].tolist())
        expected = [2 * torch.pi * f / 96.0 for f in range(1, 65)]
        assert used == pytest.approx(expected)


def test_rotary_logits_depend_on_displacement_only():
    rot = Rotary2D(heads=2, head_dim=8, wavelength=96.0)
    q, k = torch.randn(2, 8), torch.randn(2, 8)
    p_i, p_j = torch.tensor([3.0, -1.0]), torch.tensor([5.5, 2.0])

    def logit(a, b):
        return (rot.rotate(q, rot.angles(a)) * rot.rotate(k, rot.angles(b))).sum(-1)

    shift = torch.tensor([40.0, -25.0])
    assert torch.allclose(logit(p_i, p_j), logit(p_i + shift, p_j + shift), atol=1e-4)
    assert not torch.allclose(logit(p_i, p_j), logit(p_i, p_j + 1.0), atol=1e-3)


def test_feedback_adapter_reads_the_same_pi():
    bb, td = small("mast"), fleet(10)
    psi = FeedbackAdapter(in_features=32, embedding_dim=CTX, token_norm=1.0)
    out = psi(bb(td))
    assert out["agents", "feedback"].shape == (1, 10, CTX)


@pytest.mark.parametrize("path", sorted(BACKBONE_YAMLS.glob("*.yaml")), ids=lambda p: p.stem)
def test_backbone_yaml_builds_the_registered_defaults(path):
    with initialize_config_dir(config_dir=str(BACKBONE_YAMLS.parent), version_base="1.3"):
        cfg = compose(config_name="dagger_bc", overrides=[f"backbone={path.stem}"])
    mapping = OmegaConf.to_container(cfg.backbone, resolve=True)
    name = mapping.pop("name")
    assert name == path.stem and name in BACKBONES
    assert backbone_config(name, mapping) == BACKBONES[name]()


def test_every_registered_backbone_has_a_yaml():
    assert {p.stem for p in BACKBONE_YAMLS.glob("*.yaml")} == set(BACKBONES)


@pytest.mark.parametrize("settings, message", [
    ({"hidden": 250}, "not divisible by heads=8"),
    ({"hidden": 40, "heads": 4}, "not divisible by 4"),
    ({"wavelength": 0.0}, "λ must be > 0"),
    ({"r_c": -1.0}, "radius must be >= 0"),
    ({"neighbor_mode": "fast"}, "neighbor_mode"),
])
def test_bad_mast_config(settings, message):
    with pytest.raises(ValueError, match=message):
        backbone_config("mast", settings)


def test_bad_backbone_choice_and_keys():
    with pytest.raises(ValueError, match=r"choose one of \['gnn', 'language_only', 'mast', 'mlp', "
                                         r"'nocomm'\]"):
        backbone_config("transformer")
    with pytest.raises(ValueError, match="unknown GnnConfig keys \\['heads'\\]"):
        backbone_config("gnn", {"heads": 8})


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_bad_inputs_at_first_call(name):
    bb, td = small(name), fleet(10)
    wrong = td.clone()
    wrong["agents", "context"] = torch.randn(1, 10, 576)
    with pytest.raises(ValueError, match="context_dim=engine.hidden_size"):
        bb(wrong)
    nan = td.clone()
    nan["agents", "position"][0, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        bb(nan)
    with pytest.raises(ValueError, match="positive integer"):
        make_backbone(dataclasses.replace(bb.config), context_dim=0, obs_dim=OBS)
