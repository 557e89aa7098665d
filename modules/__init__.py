"""TensorDict modules of compass_rl (installed as ``compass_rl.modules``).

* :class:`LMReasoner`: the latent reasoning update ``z = φ_{1:ℓ}(P ‖ T ‖ f ‖ g)`` with a
  cached prefix.
* :class:`FeedbackAdapter`: ψ, from the backbone's output token π to the feedback token f.

The spatial backbones (MASTPolicy, GNN, MLP) arrive with the backbone layer.
"""

from compass_rl.modules.feedback import FeedbackAdapter
from compass_rl.modules.reasoner import LOOP_TOKENS, LMReasoner, PrefixCache, unique_programs

__all__ = ["FeedbackAdapter", "LMReasoner", "LOOP_TOKENS", "PrefixCache", "unique_programs"]
