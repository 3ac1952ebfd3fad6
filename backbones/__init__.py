"""Encoders that turn servo observations into a condition vector (diffhead.backbones).

Each module registers its encoder (and any decoder of its own) in `diffhead.registry` when it
is imported: a new backbone is its module plus its name on the first import line below.
GraphVS runs on plain torch; torch_geometric (the `graph` extra) is only the test oracle of
its layers.
"""

from . import corners, graphvs  # noqa: F401  (registers them)
from .corners import CornerEncoder
from .graphvs import GraphVS, GraphVSDecoder, GraphVSEncoder, GraphVSState

__all__ = ["CornerEncoder", "GraphVS", "GraphVSDecoder", "GraphVSEncoder", "GraphVSState"]
