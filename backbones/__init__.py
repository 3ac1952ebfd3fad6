"""Encoders that turn servo observations into a condition vector (diffhead.backbones).

Exports are loaded on first use, so that `import diffhead.backbones` works without the
optional dependencies of a particular encoder (GraphVS needs torch_geometric, the `graph`
extra).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "GraphVS": "graphvs",
    "GraphVSEncoder": "graphvs",
    "GraphVSDecoder": "graphvs",
    "GraphVSState": "graphvs",
    "CornerEncoder": "corners",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
    return getattr(module, name)
