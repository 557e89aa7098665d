"""Structured configs: the schemas of the config groups, registered in hydra's ConfigStore
from the dataclasses that read them, so that a misspelt key or a value of the wrong type
is refused when the config is composed, before any model is built.

======== ============================================== ========================================
group    its yamls' first defaults entry                built from
======== ============================================== ========================================
engine   ``/compass_schema/engine@_here_: engine``      :class:`~compass_rl.language.engines.EngineConfig`
backbone ``/compass_schema/backbone@_here_: <name>``    the backbone's config in ``BACKBONES``
model    ``/compass_schema/model@_here_: model``        :class:`~compass_rl.config.ModelConfig`
expert   ``/compass_schema/expert@_here_: expert``      :class:`~compass_rl.config.ExpertConfig`
======== ============================================== ========================================

The schemas live under their own group, ``compass_schema``, so a recipe whose own keys share
a group's name is not given that group. Hydra imports
``compass_rl.conf`` when it reads the recipes' search path (``pkg://compass_rl.conf``), and
that import calls :func:`register_configs`; a config of one's own that uses the groups puts
the same entry in its ``hydra.searchpath``.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Any, Optional

from hydra.core.config_store import ConfigStore

from compass_rl.cli import SCHEMAS
from compass_rl.config import ExpertConfig, ModelConfig
from compass_rl.language.engines import EngineConfig
from compass_rl.modules.registry import BACKBONES

#: The primitive types OmegaConf checks.
_PRIMITIVES = (int, float, bool, str)


def _checkable(tp) -> Any:
    """``tp`` as a type OmegaConf can check: primitives, ``Optional`` of one, lists of one
    (tuples become lists); anything else is ``Any`` (the dataclass checks it when built)."""
    if tp in _PRIMITIVES:
        return tp
    if dataclasses.is_dataclass(tp):
        return schema(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1 and len(args) == 2 and _checkable(rest[0]) is not Any:
            return Optional[_checkable(rest[0])]
        return Any
    if origin in (list, tuple) and args and args[0] in _PRIMITIVES:
        if origin is list or len(args) == 1 or args[1] is Ellipsis:
            return list[args[0]]
    return Any


@functools.cache
def schema(cls: type, *, labelled: bool = False) -> type:
    """A mutable dataclass with the init fields of dataclass ``cls`` (their defaults, types
    OmegaConf can check); ``labelled`` adds the group entry's ``name`` label."""
    hints = typing.get_type_hints(cls)
    specs = [("name", str, dataclasses.field(default=dataclasses.MISSING))] if labelled else []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if f.default is not dataclasses.MISSING:
            value = f.default
            default = (dataclasses.field(default_factory=lambda v=value: list(v))
                       if isinstance(value, (list, tuple)) else dataclasses.field(default=value))
        elif dataclasses.is_dataclass(hints[f.name]):
            default = dataclasses.field(default_factory=schema(hints[f.name]))
        elif f.default_factory is not dataclasses.MISSING:
            default = dataclasses.field(default_factory=f.default_factory)
        else:
            default = dataclasses.field()
        specs.append((f.name, _checkable(hints[f.name]), default))
    if labelled:  # a label without a default must come first: dataclass field order
        specs[0] = ("name", str)
    return dataclasses.make_dataclass(f"{cls.__name__}Schema", specs)


def register_configs() -> None:
    """Store the group schemas in hydra's ConfigStore (idempotent)."""
    store = ConfigStore.instance()
    store.store(group=f"{SCHEMAS}/engine", name="engine", node=schema(EngineConfig))
    store.store(group=f"{SCHEMAS}/expert", name="expert",
                node=schema(ExpertConfig, labelled=True))
    store.store(group=f"{SCHEMAS}/model", name="model", node=schema(ModelConfig))
    for name, config in BACKBONES.items():
        store.store(group=f"{SCHEMAS}/backbone", name=name, node=schema(config, labelled=True))

