"""FeedbackAdapter ψ: the backbone's output token π_i → the feedback token f_i (LM space)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from compass_rl.keys import FEEDBACK, PI
from compass_rl.precision import autocast


class FeedbackAdapter(TensorDictModuleBase):
    """ψ: an MLP from π (``[*, in_features]``) to the LM's embedding space (``[*, d_LM]``).

    The input is layer-normalised, so the initial feedback does not depend on the
    backbone's scale; the output layer is then scaled at construction so that the feedback
    token's mean norm equals ``token_norm`` (pass the engine's
    :meth:`~compass_rl.language.engines.Engine.embedding_norm`): a feedback token starts on the
    scale of the LM's own tokens.

    Args:
        in_features: width of π.
        embedding_dim: ``d_LM`` of the engine.
        token_norm: target mean norm of the feedback tokens at initialisation.
        hidden: width of the hidden layer.
        in_key: where π is read.
        out_key: where f is written.
        seed: initialisation seed.
        rest: the token f is centred on, ``f = rest + MLP(π)`` (``[d_LM]``; ``None``: 0, the
            paper's ψ). It is also the feedback of a robot that has none yet (an episode's
            first reasoning step, the language stage). f = 0 is a singular point of the
            LM's first RMSNorm: measured on SmolLM2 at ℓ = 30, ``|dz| / |df|`` is 3,370
            at f = 0 against 22 at the embedding of ".", so a loop stage that starts from
            f = 0 loses the command at its first update. A real token's embedding as the
            rest point removes that.

    Examples:
        >>> psi = FeedbackAdapter(in_features=256, embedding_dim=576, token_norm=3.2)
        >>> psi.adapt(torch.randn(64, 256)).norm(dim=-1).mean().item()  # doctest: +SKIP
        3.2
    """

    def __init__(self, *, in_features: int, embedding_dim: int, token_norm: float,
                 hidden: int = 256, in_key=PI, out_key=FEEDBACK, seed: int = 0,
                 rest: torch.Tensor | None = None):
        super().__init__()
        for name, value in (("in_features", in_features), ("embedding_dim", embedding_dim),
                            ("hidden", hidden)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} is invalid: it must be a positive integer")
        if not token_norm > 0:
            raise ValueError(f"token_norm={token_norm!r} is invalid: pass the engine's "
                             "embedding_norm() (> 0)")
        if rest is not None and tuple(rest.shape) != (embedding_dim,):
            raise ValueError(f"rest has shape {tuple(rest.shape)}: it must be one token "
                             f"[{embedding_dim}] of the LM's embedding space")
        self.in_keys = [in_key]
        self.out_keys = [out_key]
        #: dtype of the matmuls (autocast; weights stay float32).
        self.compute_dtype = torch.float32
        # Not persistent: it is rebuilt from the config (model.feedback.rest).
        self.register_buffer("rest", torch.zeros(embedding_dim) if rest is None
                             else rest.detach().float().clone(), persistent=False)
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.net = nn.Sequential(nn.LayerNorm(in_features), nn.Linear(in_features, hidden),
                                     nn.GELU(), nn.Linear(hidden, embedding_dim))
            with torch.no_grad():
                probe = self.net(torch.randn(4096, in_features)).norm(dim=-1).mean()
                scale = token_norm / float(probe)
                self.net[-1].weight.mul_(scale)
                self.net[-1].bias.mul_(scale)

    @torch.no_grad()
    def start_silent(self) -> None:
        """Zero the output layer, so f = ``rest`` until training moves it: a loop stage
        continued from a language-stage policy (trained at f = rest) starts exactly where
        that ended. Gradients still reach the output layer, and through it the rest of ψ.

        With ``rest`` = 0 this starts at the singular point f = 0 (see the class doc): the
        first update already moves z far (SmolLM2: BC loss 0.14 -> 34 after one AdamW step
        at lr 1e-5 for ψ)."""
        self.net[-1].weight.zero_()
        self.net[-1].bias.zero_()

    def adapt(self, pi: torch.Tensor) -> torch.Tensor:
        """f = rest + ψ(π) (float32; the matmuls in :attr:`compute_dtype`)."""
        with autocast(self.compute_dtype, pi.device):
            return self.rest + self.net(pi).float()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.adapt(tensordict.get(self.in_keys[0])))
        return tensordict
