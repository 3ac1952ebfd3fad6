"""DiffusionDecoder and RegressionDecoder (`diffhead.adapters.decoders`): feature (B, F) ->
twist chunk (B, H, 6), their loss, and the head and output checks."""

from __future__ import annotations

import pytest
import torch

from diffhead.adapters import DiffusionDecoder, RegressionDecoder
from diffhead.heads import DiffusionHead, RegressionHead


def test_decoders_shapes_and_loss_gradients():
    torch.manual_seed(0)
    feature = torch.randn(5, 16)
    target = torch.randn(5, 3, 6) * 0.3
    for dec in (
        DiffusionDecoder(DiffusionHead(16, horizon=3, width=32, depth=1)),
        RegressionDecoder(RegressionHead(16, horizon=3, width=32, depth=1)),
    ):
        assert dec.in_features == 16 and dec.horizon == 3
        chunk = dec(feature)
        assert chunk.shape == (5, 3, 6) and torch.isfinite(chunk).all()
        loss = dec.loss(feature, target)
        assert loss.dim() == 0 and torch.isfinite(loss)
        loss.backward()
        assert all(p.grad is not None for p in dec.parameters())
    twist_dec = DiffusionDecoder(DiffusionHead(16, width=32, depth=1), output="twist")
    assert twist_dec(feature).shape == (5, 6)
    assert torch.isfinite(twist_dec.loss(feature, target[:, 0]))  # (B, 6) target when H = 1


def test_decoders_reject_the_wrong_head_and_name_valid_outputs():
    with pytest.raises(TypeError, match="DiffusionHead"):
        DiffusionDecoder(RegressionHead(16, width=32, depth=1))
    with pytest.raises(TypeError, match="RegressionHead"):
        RegressionDecoder(DiffusionHead(16, width=32, depth=1))
    with pytest.raises(ValueError, match="action_dim=8"):
        DiffusionDecoder(DiffusionHead(16, action_dim=6, width=32, depth=1))
    with pytest.raises(ValueError, match="chunk, twist"):
        DiffusionDecoder(DiffusionHead(16, width=32, depth=1), output="first")
