"""packline: a robotic packaging line as a pure-functional JAX simulation.

``EnvConfig``, ``EnvParams`` and ``make_params`` are loaded on first use (PEP 562),
so that importing a subpackage that needs no JAX (``packline.deploy.runtime``, the
policy runtime a machine hosts) does not load it. Importing ``packline`` sets one XLA
CPU option before JAX starts (:mod:`packline.xla_options`: one line's loops compiled
as single kernels); it touches only the environment variable ``XLA_FLAGS``.
"""

from __future__ import annotations

import importlib
from typing import Any

from packline import xla_options

xla_options.apply()

__version__ = "0.1.0"
__all__ = ["EnvConfig", "EnvParams", "make_params", "__version__"]

_LAZY = ("EnvConfig", "EnvParams", "make_params")  # from packline.config


def __getattr__(name: str) -> Any:
    """The JAX-side names of ``__all__``, imported from ``packline.config`` when asked for."""
    if name not in _LAZY:
        raise AttributeError(f"module 'packline' has no attribute {name!r}")
    value = getattr(importlib.import_module("packline.config"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
