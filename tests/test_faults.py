"""Communication faults: a perfect faulty channel is the plain pass; delays and losses act
on exactly the messages they should."""

import pytest
import torch

from compass_rl.evaluation.faults import FaultConfig, FaultyChannel
from compass_rl.modules import backbone_config, make_backbone


def mast():
    return make_backbone(backbone_config("mast", {"hidden": 32, "layers": 2, "heads": 2,
                                                  "neighbor_mode": "dense"}),
                         context_dim=3, obs_dim=5)


def chain(n=6):
    pos = torch.stack([torch.arange(n) * 3.0, torch.zeros(n)], -1)[None]  # 3 m apart
    gen = torch.Generator().manual_seed(0)
    return torch.randn(1, n, 3, generator=gen), torch.randn(1, n, 5, generator=gen), pos


def test_no_delay_no_loss_is_the_plain_pass():
    bb = mast()
    ctx, obs, pos = chain()
    plain = bb.tokens(ctx, obs, pos)
    bb.channel = FaultyChannel(FaultConfig())
    assert torch.allclose(bb.tokens(ctx, obs, pos), plain, atol=1e-5)


def test_delayed_messages_are_the_senders_old_tokens():
    bb = mast()
    ctx, obs, pos = chain()
    changed = ctx.clone()
    changed[:, 1] += 3.0  # robot 0's neighbour changes its context at step 2
    bb.channel = FaultyChannel(FaultConfig(delay_steps=1))
    bb.tokens(ctx, obs, pos)  # step 1
    late = bb.tokens(changed, obs, pos)[:, 0]  # step 2: robot 0 still hears step 1
    bb.channel = FaultyChannel(FaultConfig(delay_steps=1))
    bb.tokens(ctx, obs, pos)
    same = bb.tokens(ctx, obs, pos)[:, 0]
    assert torch.allclose(late, same, atol=1e-5)
    bb.channel = None
    assert not torch.allclose(bb.tokens(changed, obs, pos)[:, 0], same, atol=1e-4)


def test_lost_messages_leave_a_robot_alone():
    bb = mast()
    ctx, obs, pos = chain()
    other = ctx.clone()
    other[:, 1:] += 3.0
    bb.channel = FaultyChannel(FaultConfig(loss=1.0))
    alone = bb.tokens(ctx, obs, pos)[:, 0]
    bb.channel.reset()
    assert torch.allclose(bb.tokens(other, obs, pos)[:, 0], alone, atol=1e-6)
    bb.channel = FaultyChannel(FaultConfig(loss=0.5, seed=1))
    heard = [not torch.allclose(bb.tokens(other, obs, pos)[:, 0], alone, atol=1e-4)
             for _ in range(12)]  # a fresh draw every control step
    assert any(heard) and not all(heard)


def test_faults_need_mast_and_valid_settings():
    gnn = make_backbone(backbone_config("gnn", {"hidden": 32, "layers": 2}), context_dim=3,
                        obs_dim=5)
    gnn.channel = FaultyChannel(FaultConfig(loss=0.1))
    with pytest.raises(TypeError, match="use backbone=mast"):
        gnn.tokens(*chain())
    with pytest.raises(ValueError, match="loss=2"):
        FaultConfig(loss=2)
