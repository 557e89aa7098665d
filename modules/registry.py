"""The backbone registry: ``backbone=<name>`` in every recipe."""

from __future__ import annotations

from compass_rl.modules.ablations import LanguageOnlyConfig, NoCommConfig
from compass_rl.modules.backbone import BackboneConfig
from compass_rl.modules.gnn import GnnConfig
from compass_rl.modules.mlp import MlpConfig
from compass_rl.modules.mast import MastConfig

#: Backbone name -> config dataclass (a yaml per entry in recipes/config/backbone/).
BACKBONES: dict[str, type[BackboneConfig]] = {
    "mast": MastConfig, "gnn": GnnConfig, "mlp": MlpConfig,
    # the paper's ablations (compass_rl.modules.ablations)
    "nocomm": NoCommConfig, "language_only": LanguageOnlyConfig,
}


def backbone_name(config: BackboneConfig) -> str:
    """The registry name of ``config``'s backbone (its dataclass's entry in ``BACKBONES``;
    an unregistered one: its class name)."""
    return next((name for name, cls in BACKBONES.items() if type(config) is cls),
                type(config).__name__)


def backbone_config(name: str, settings: dict | None = None) -> BackboneConfig:
    """The config of backbone ``name`` with ``settings`` (e.g. a yaml node without ``name``).

    Raises:
        ValueError: unknown name (the error lists the registered ones) or unknown keys.
    """
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}: choose one of {sorted(BACKBONES)}")
    cls = BACKBONES[name]
    settings = dict(settings or {})
    allowed = set(cls.__dataclass_fields__)
    unknown = sorted(set(settings) - allowed)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {unknown}: allowed are {sorted(allowed)}")
    return cls(**settings)
