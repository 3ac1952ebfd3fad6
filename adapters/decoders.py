"""Decoders: a feature (B, F) -> a twist chunk, through an action head and the velocity codec."""

from __future__ import annotations

import torch
from torch import nn

from diffhead.codec import VelocityCodec
from diffhead.heads import ActionHead, DiffusionHead, HeadConfig, RegressionHead, build_head

OUTPUTS = ("chunk", "twist")


class HeadDecoder(nn.Module):
    """feature (B, F) -> twist chunk (B, H, 6) = codec.decode(head.sample(feature)).

    Args:
        head: any ActionHead with action_dim 8 (DiffusionHead or RegressionHead).
        codec: maps twists to the head's [-1, 1]^8 actions; default `VelocityCodec()`.
        output: "chunk" returns (B, H, 6); "twist" returns the first action (B, 6), for a
            decoder that must stand exactly where a (B, 6) regression decoder stood.
    """

    kind = "head"

    def __init__(
        self, head: ActionHead, codec: VelocityCodec | None = None, *, output: str = "chunk"
    ) -> None:
        super().__init__()
        codec = VelocityCodec() if codec is None else codec
        if head.action_dim != codec.action_dim:
            raise ValueError(
                f"the head makes {head.action_dim}-d actions but the codec needs "
                f"{codec.action_dim}; build the head with action_dim={codec.action_dim}"
            )
        if output not in OUTPUTS:
            raise ValueError(f"unknown output {output!r}; valid: {', '.join(OUTPUTS)}")
        self.head, self.codec, self.output = head, codec, output
        self.sampling: dict = {}  # overrides for head.sample (e.g. {"steps": 2}); not saved

    @property
    def in_features(self) -> int:
        return self.head.cond_dim

    @property
    def horizon(self) -> int:
        return self.head.horizon

    def sample(self, feature: torch.Tensor, generator: torch.Generator | None = None):
        """A twist chunk (B, H, 6) in the head's units (m/s, rad/s unless the encoder scales)."""
        return self.codec.decode(self.head.sample(feature, generator=generator, **self.sampling))

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        chunk = self.sample(feature)
        return chunk[:, 0] if self.output == "twist" else chunk

    def loss(self, feature: torch.Tensor, expert_twist: torch.Tensor) -> torch.Tensor:
        """The head's loss on codec-encoded expert twists (B, H, 6) (or (B, 6) when H = 1)."""
        if expert_twist.dim() == 2 and self.horizon == 1:
            expert_twist = expert_twist.unsqueeze(1)
        if expert_twist.shape[1:] != (self.horizon, 6):
            raise ValueError(f"expert_twist must be (B, {self.horizon}, 6) twist chunks, got "
                             f"{tuple(expert_twist.shape)}")
        return self.head.loss(feature, self.codec.encode(expert_twist.to(feature.dtype)))

    def config(self) -> dict:
        return {"type": self.kind, "head": self.head.config.to_dict(),
                "codec": self.codec.to_dict(), "output": self.output}

    @classmethod
    def from_config(cls, cfg: dict) -> HeadDecoder:
        head = build_head(HeadConfig.from_dict(cfg["head"]))
        return cls(head, VelocityCodec.from_dict(cfg["codec"]), output=cfg.get("output", "chunk"))


class DiffusionDecoder(HeadDecoder):
    """A HeadDecoder whose head is a DiffusionHead (flow or DDPM)."""

    kind = "diffusion"

    def __init__(self, head: DiffusionHead, codec: VelocityCodec | None = None, **kw) -> None:
        if not isinstance(head, DiffusionHead):
            raise TypeError(f"DiffusionDecoder needs a DiffusionHead, got {type(head).__name__}")
        super().__init__(head, codec, **kw)


class RegressionDecoder(HeadDecoder):
    """A HeadDecoder whose head is the paper's RegressionHead (same trunk, no time embedding)."""

    kind = "regression"

    def __init__(self, head: RegressionHead, codec: VelocityCodec | None = None, **kw) -> None:
        if not isinstance(head, RegressionHead):
            raise TypeError(f"RegressionDecoder needs a RegressionHead, got {type(head).__name__}")
        super().__init__(head, codec, **kw)
