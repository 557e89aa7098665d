"""TensorDict modules of compass_rl (installed as ``compass_rl.modules``).

* :class:`CompassPolicy`: the whole controller, a ``TensorDictSequential`` control step
  (:attr:`CompassPolicy.pipeline`) over the parts below; :class:`ProgramTable` (which
  program each robot reads) and :class:`CommandReader` (z -> the command).
* :class:`LMReasoner`: the latent reasoning update ``z = φ_{1:ℓ}(P ‖ T ‖ f ‖ g)`` with a
  cached prefix.
* :class:`FeedbackAdapter`: ψ, from the backbone's output token π to the feedback token f.
* Backbones (:data:`BACKBONES`): :class:`MASTPolicy`, :class:`GNNPolicy`,
  :class:`MLPPolicy`, built with :func:`make_backbone`; :class:`DecentralizedExecutor`
  runs any of them robot by robot; the ablations ``nocomm`` and ``language_only``
  (:mod:`compass_rl.modules.ablations`) are registered backbones too.
"""

from compass_rl.modules.ablations import LanguageOnlyConfig, NeighbourText, NoCommConfig
from compass_rl.modules.backbone import Backbone, BackboneConfig, Neighbourhood, make_backbone
from compass_rl.modules.decentralized import DecentralizedExecutor
from compass_rl.modules.feedback import FeedbackAdapter
from compass_rl.modules.gnn import GnnConfig, GNNPolicy
from compass_rl.modules.mlp import MlpConfig, MLPPolicy
from compass_rl.modules.mast import MastConfig, MASTPolicy
from compass_rl.modules.reasoner import LOOP_TOKENS, LMReasoner, PrefixCache, unique_programs
from compass_rl.modules.registry import BACKBONES, backbone_config
from compass_rl.modules.policy import CompassPolicy, ProgramTable
from compass_rl.modules.reader import CommandReader

__all__ = ["BACKBONES", "Backbone", "BackboneConfig", "CommandReader", "CompassPolicy",
           "DecentralizedExecutor", "FeedbackAdapter", "ProgramTable",
           "GNNPolicy", "GnnConfig", "LMReasoner", "LOOP_TOKENS", "LanguageOnlyConfig",
           "MASTPolicy", "MLPPolicy", "MastConfig", "MlpConfig", "NeighbourText", "Neighbourhood",
           "NoCommConfig", "PrefixCache", "backbone_config",
           "make_backbone", "unique_programs"]
