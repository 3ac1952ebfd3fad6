"""The training presets that produce the shipped checkpoints (`diffhead train --preset NAME`).

All five share one budget (frames, updates, envs, network size) so that Table I compares the
heads and the inputs at an equal training budget; only the head and the input change.
"""

from __future__ import annotations

from .config import TrainConfig

_BASE = TrainConfig(frames=600_000, num_envs=128, frames_per_update=32, eval_every=100_000)

PRESETS: dict[str, TrainConfig] = {
    "diffusionvs": _BASE,
    "diffusionvs-ddpm": _BASE.replace(objective="ddpm"),
    "regression": _BASE.replace(head="regression"),
    "diffusionvs-pose": _BASE.replace(with_pose=True),
    "regression-pose": _BASE.replace(head="regression", with_pose=True),
}


def preset(name: str) -> TrainConfig:
    """The TrainConfig of a shipped checkpoint."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    return PRESETS[name]
