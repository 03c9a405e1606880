"""Typed schemas of the Hydra config tree (``conf/``) and the algorithm schema registry.

Every algorithm module defines a dataclass that subclasses :class:`AlgoConfig` and registers it with
:func:`register_algo_schema`; ``conf/algo/<name>.yaml`` then lists ``<name>_schema`` first in its defaults, so a
wrong field or a wrong type is a Hydra error naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["AlgoConfig", "register_algo_schema", "ALGO_SCHEMAS", "ALGORITHM_MODULES"]

#: Modules whose import registers algorithm schemas (imported by the recipes before composing the config).
ALGORITHM_MODULES: list[str] = ["tb3nav.modules.model_free", "tb3nav.modules.dreamer"]

#: name -> schema dataclass, filled by :func:`register_algo_schema`.
ALGO_SCHEMAS: dict[str, type] = {}


@dataclass
class AlgoConfig:
    """Fields every algorithm config has.

    Attributes:
        name: the algorithm's name (for run names and logs only; the loop never branches on it).
        builder: ``"package.module:function"``; ``function(cfg, env, device) -> tb3nav.platform.algorithm.Algorithm``.
        presets: named partial overrides of this config (e.g. ``debug``: tiny sizes for CI), applied by the
            platform when ``experiment.algo_preset`` names one.
    """

    name: str = "???"
    builder: str = "???"
    presets: dict[str, Any] = field(default_factory=dict)


def register_algo_schema(name: str, schema: type) -> type:
    """Register ``schema`` (a dataclass subclassing :class:`AlgoConfig`) as ``algo/<name>_schema``."""
    if not issubclass(schema, AlgoConfig):
        raise TypeError(f"{schema!r} must subclass AlgoConfig")
    ALGO_SCHEMAS[name] = schema
    return schema
