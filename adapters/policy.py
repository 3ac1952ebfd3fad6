"""`ServoPolicy`: an encoder, a decoder and a receding-horizon action queue.

The network parts (encoder, decoder) are stateless modules; everything that carries over
between control steps (the action queue, a recurrent encoder's state, the sampling generator)
lives here, in the thin policy wrapper, and `reset(mask)` clears it per environment.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import nn

from diffhead.obs import ServoObs
from diffhead.serialization import (
    checkpoint_paths,
    load_checkpoint,
    load_state_dict_strict,
    save_checkpoint,
)

from .decoders import DiffusionDecoder, RegressionDecoder

CHECKPOINT_FORMAT = "diffhead.policy/1"


def obs_to_tensors(obs: ServoObs, dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    """The network view of a ServoObs: float tensors, plus `valid` as bool. Privileged fields
    come along when present (an encoder that does not read them ignores them)."""
    out = {"valid": torch.as_tensor(np.asarray(obs.valid, dtype=bool))}
    for key in ("current", "desired", "pose", "points_star"):
        value = getattr(obs, key)
        if value is not None:
            out[key] = torch.as_tensor(np.asarray(value), dtype=dtype)
    return out


def shipped_checkpoints() -> list[str]:
    """Names of the checkpoints shipped inside the package (`ServoPolicy.load(name)`)."""
    folder = resources.files("diffhead") / "checkpoints"
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


def _build_encoder(cfg: dict) -> nn.Module:
    kind = cfg.get("type")
    if kind == "corners":
        from diffhead.backbones.corners import CornerEncoder

        return CornerEncoder(**{k: v for k, v in cfg.items() if k != "type"})
    if kind == "graphvs":
        from diffhead.backbones.graphvs import GraphVSEncoder

        return GraphVSEncoder.from_config(cfg)
    raise ValueError(f"unknown encoder type {kind!r}; valid: corners, graphvs")


def _build_decoder(cfg: dict) -> nn.Module:
    kind = cfg.get("type")
    if kind == "diffusion":
        return DiffusionDecoder.from_config(cfg)
    if kind == "regression":
        return RegressionDecoder.from_config(cfg)
    if kind == "graphvs":
        from diffhead.backbones.graphvs import GraphVSDecoder

        return GraphVSDecoder.from_config(cfg)
    raise ValueError(f"unknown decoder type {kind!r}; valid: diffusion, regression, graphvs")


class ServoPolicy(nn.Module):
    """encoder + decoder as a servo policy: `reset(mask)`, `act(obs) -> twist (B, 6)`.

    Every `n_act` control steps an environment samples a new chunk of `horizon` twists and
    executes its first `n_act` (receding horizon); in between, `act` pops the queue. Default
    n_act = max(1, horizon // 2), as in Diffusion Policy (plan 16, execute 8): half a chunk is
    executed open-loop, the rest is replanned with fresh observations.

    An environment whose points the encoder cannot use (e.g. the tag is not detected: a corner
    encoder needs all four corners) gets a zero twist and replans as soon as it sees again.

    Args:
        encoder: the encoder protocol of `diffhead.backbones` (forward(obs, state) ->
            (feature, state), feature_dim, n_obs, reset_state, twist_scale, can_act).
        decoder: DiffusionDecoder, RegressionDecoder or any module with forward(feature) ->
            twist chunk (B, H, 6) (or (B, 6)) and loss(feature, twist (B, H, 6)).
        n_act: actions executed per plan, 1 <= n_act <= horizon.
        board: the TagBoard config (dict) the policy was trained on, read by `evaluate`.
        seed: seeds the sampling noise of `act` (reproducible rollouts).
        meta: free JSON-ready facts saved with the checkpoint (training config, figures).
    """

    def __init__(
        self,
        encoder: nn.Module,
        decoder: nn.Module,
        *,
        n_act: int | None = None,
        board: dict | None = None,
        seed: int = 0,
        meta: dict | None = None,
    ) -> None:
        super().__init__()
        self.encoder, self.decoder = encoder, decoder
        in_features = getattr(decoder, "in_features", None)
        if in_features is not None and in_features != encoder.feature_dim:
            raise ValueError(
                f"decoder expects {in_features}-d features but the encoder makes "
                f"{encoder.feature_dim}"
            )
        self.horizon = int(getattr(decoder, "horizon", 1))
        n_act = max(1, self.horizon // 2) if n_act is None else int(n_act)
        if not 1 <= n_act <= self.horizon:
            raise ValueError(f"n_act must be in [1, horizon={self.horizon}], got {n_act}")
        self.n_act, self.board, self.seed = n_act, board, int(seed)
        self.meta = dict(meta or {})
        self.generator = torch.Generator().manual_seed(self.seed)
        self._queue: np.ndarray | None = None  # (B, n_act, 6) planned twists
        self._next: np.ndarray | None = None  # (B,) index of the next queued twist
        self._state = None  # the encoder's recurrent state, None = new targets

    def __repr__(self) -> str:
        head = getattr(self.decoder, "head", None)
        what = type(self.decoder).__name__
        if head is not None:
            c = head.config
            what += f"({c.objective}" + (f", {c.sampler} {c.steps}" if c.steps else "") + ")"
        name = getattr(self, "name", None)
        return (f"ServoPolicy({name + ': ' if name else ''}{type(self.encoder).__name__}, {what}, "
                f"horizon={self.horizon}, n_act={self.n_act})")

    @property
    def n_obs(self) -> int:
        return int(self.encoder.n_obs)

    # ---- the policy interface -------------------------------------------------------------
    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start new episodes: all (mask None) or those with mask[i] True (B,) bool."""
        if mask is None or self._next is None:
            self._queue = self._next = self._state = None
            if mask is None:
                self.generator.manual_seed(self.seed)
            return
        mask = np.asarray(mask)
        if mask.shape != self._next.shape or mask.dtype != bool:
            raise ValueError(f"mask must be a ({self._next.shape[0]},) bool array, got "
                             f"{mask.shape} {mask.dtype}")
        self._next[mask] = self.n_act
        if self._state is not None:
            self._state = self.encoder.reset_state(self._state, torch.from_numpy(mask))

    def _check(self, obs: ServoObs) -> None:
        if not isinstance(obs, ServoObs):
            raise TypeError(f"act() needs a ServoObs, got {type(obs).__name__}")
        obs.validate()
        if obs.n_obs != self.n_obs:
            raise ValueError(f"this policy reads n_obs={self.n_obs} frames, got {obs.n_obs}")
        n = getattr(self.encoder, "n_points", None)
        if n is not None and obs.n_points != n:
            raise ValueError(f"this policy reads {n} points per frame, got {obs.n_points}")

    @torch.no_grad()
    def act(self, obs: ServoObs) -> np.ndarray:
        """Twists (B, 6) float64 in the camera frame (m/s, rad/s) for a batch of observations."""
        self._check(obs)
        b = obs.batch_size
        if self._next is None or self._next.shape[0] != b:
            self._queue = np.zeros((b, self.n_act, 6))
            self._next = np.full(b, self.n_act)
            self._state = None
        x = obs_to_tensors(obs, self._dtype())
        ok = self.encoder.can_act(x["valid"]).numpy()
        need = ok & (self._next >= self.n_act)
        stateful = self._state is not None or getattr(self.encoder, "stateful", False)
        if stateful:  # a recurrent encoder sees every frame
            feature, self._state = self.encoder(x, self._state)
        if need.any():
            idx = torch.from_numpy(np.flatnonzero(need))
            every = bool(need.all())  # the common case: no subset copies
            sub = x if every else {k: v[idx] for k, v in x.items()}
            if stateful:
                feat = feature if every else feature[idx]
            else:
                feat = self.encoder(sub, None)[0]
            chunk = self._sample(feat) * self.encoder.twist_scale(sub)[:, None, :]
            self._queue[need] = chunk[:, : self.n_act].double().numpy()
            self._next[need] = 0
        twist = np.zeros((b, 6))
        rows = np.flatnonzero(ok)
        twist[rows] = self._queue[rows, self._next[rows]]
        self._next[rows] += 1
        self._next[~ok] = self.n_act  # replan once the points are seen again
        return twist

    def _sample(self, feature: torch.Tensor) -> torch.Tensor:
        """Twist chunk (B, H, 6) from the decoder, with the policy's generator when it has one."""
        if hasattr(self.decoder, "sample"):
            chunk = self.decoder.sample(feature, generator=self.generator)
        else:
            chunk = self.decoder(feature)
        return chunk if chunk.dim() == 3 else chunk.unsqueeze(1)

    def _dtype(self) -> torch.dtype:
        p = next(iter(self.decoder.parameters()), None)
        return torch.float32 if p is None else p.dtype

    # ---- training ---------------------------------------------------------------------------
    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Imitation loss on a batch of observation tensors plus "expert" twists (B, H, 6)."""
        if "expert" not in batch:
            raise KeyError("the batch needs 'expert' twist chunks (B, H, 6)")
        feature, _ = self.encoder(batch, None)
        target = batch["expert"] / self.encoder.twist_scale(batch)[:, None, :]
        return self.decoder.loss(feature, target.to(feature.dtype))

    # ---- checkpoints ------------------------------------------------------------------------
    def config(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "encoder": self.encoder.config(),
            "decoder": self.decoder.config(),
            "n_act": self.n_act,
            "board": self.board,
            "seed": self.seed,
            "meta": self.meta,
        }

    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write <stem>.safetensors (weights) and <stem>.json (config); see `load`."""
        return save_checkpoint(path, self.state_dict(), self.config())

    @classmethod
    def from_config(cls, cfg: dict) -> ServoPolicy:
        if cfg.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"not a policy config ({CHECKPOINT_FORMAT}): {cfg.get('format')!r}")
        return cls(_build_encoder(cfg["encoder"]), _build_decoder(cfg["decoder"]),
                   n_act=cfg["n_act"], board=cfg.get("board"), seed=cfg.get("seed", 0),
                   meta=cfg.get("meta"))  # fmt: skip

    @classmethod
    def load(cls, name_or_path: str | os.PathLike) -> ServoPolicy:
        """Load a checkpoint by path, or a shipped one by name (`shipped_checkpoints()`).

        Weights must match the rebuilt network exactly (no missing, extra or reshaped keys).
        """
        weights, _ = checkpoint_paths(name_or_path)
        if not weights.is_file():
            shipped = shipped_checkpoints()
            if str(name_or_path) not in shipped:
                raise FileNotFoundError(
                    f"no checkpoint at {weights} and no shipped checkpoint named "
                    f"{str(name_or_path)!r}; shipped: {', '.join(shipped) or 'none'}"
                )
            folder = resources.files("diffhead") / "checkpoints"
            name_or_path = Path(str(folder / str(name_or_path)))
        tensors, cfg = load_checkpoint(name_or_path)
        policy = cls.from_config(cfg)
        load_state_dict_strict(policy, tensors)
        policy.name = Path(str(name_or_path)).name  # for repr and reports; not saved
        return policy.eval()
