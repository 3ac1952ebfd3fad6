"""Action heads: a condition vector (B, C) -> an action chunk (B, H, D) in [-1, 1].

`DiffusionHead` (flow matching or DDPM) and `RegressionHead` (the paper's regression baseline)
share one interface, so either can stand where a regression decoder stood:

    loss(cond (B, C), action (B, H, D)) -> scalar      # training objective
    sample(cond (B, C), steps=None, generator=None) -> (B, H, D), clipped to [-1, 1]
    forward(cond) == sample(cond)

Each head is described by a `HeadConfig` (stored as `head.config`, saved next to the weights).
Sampling defaults: flow 4 Euler steps; DDPM with the DDIM sampler (eta = 0, trailing spacing)
in 10 steps; `sampler="ddpm"` runs the ancestral sampler over all K = 100 steps.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import torch
import torch.nn.functional as F
from torch import nn

from diffhead._checks import check_tensor
from diffhead._config import DictConfig
from diffhead.denoiser import Denoiser, RegressionTrunk
from diffhead.schedules import (
    CosineSchedule,
    ddpm_denoise,
    euler_integrate,
    flow_interpolate,
    flow_times,
)
from diffhead.serialization import load_checkpoint, load_state_dict_strict, save_checkpoint

OBJECTIVES = ("flow", "ddpm", "regression")
FLOW_PREDICTIONS = ("data", "velocity")
SAMPLERS_OF = {"flow": ("euler",), "ddpm": ("ddim", "ddpm"), "regression": ()}
DEFAULT_STEPS = {"euler": 4, "ddim": 10}  # "ddpm" runs all num_train_steps
CHECKPOINT_FORMAT = "diffhead.head/1"

H = TypeVar("H", bound="ActionHead")


def _default_steps(sampler: str, num_train_steps: int) -> int:
    return num_train_steps if sampler == "ddpm" else DEFAULT_STEPS[sampler]


@dataclass(frozen=True)
class HeadConfig(DictConfig):
    """Everything needed to rebuild a head (its weights aside).

    Attributes:
        cond_dim: C, width of the condition vector.
        action_dim: D, per-step action width (8 for the velocity codec).
        horizon: H, actions per chunk.
        objective: "flow" | "ddpm" (DiffusionHead) or "regression" (RegressionHead).
        width, depth: trunk width and number of residual blocks.
        steps: default sampling steps; None resolves to 4 (euler), 10 (ddim) or
            num_train_steps (ddpm). Always None for regression.
        sampler: "euler" (flow), "ddim" | "ddpm" (ddpm); None resolves to the first of these.
        num_train_steps: K, DDPM training steps (cosine schedule).
        time_dim: sinusoidal time-embedding features.
        prediction: flow only. "data" (default): the network predicts the clean action x_hat,
            the sampler's velocity is v = (x_hat - z_t) / (1 - t), and the loss is
            |x_hat - x|^2 = (1 - t)^2 |v_hat - (x - eps)|^2, the paper's velocity loss
            weighted by (1 - t)^2. "velocity": the network predicts v = x - eps directly, the
            paper's Algorithm 1 unweighted. With a deterministic expert the unweighted loss is
            dominated by t near 1, where any error in x is amplified by 1 / (1 - t), and it
            learns the servo map far more slowly (README, "Design choices"); the sampler never
            queries t > 1 - 1/steps. None for ddpm and regression.
        temperature: default scale of the sampler's initial noise, in [0, 1] (1 for
            regression). 1 samples the learned distribution; 0 starts from z = 0, so the action
            is a deterministic, smooth function of the condition: the right default for a
            policy that replans every control step with horizon 1 (GraphDiffVS), where fresh
            noise each step would show up as jitter.
    """

    cond_dim: int
    action_dim: int = 8
    horizon: int = 1
    objective: str = "flow"
    width: int = 256
    depth: int = 3
    steps: int | None = None
    sampler: str | None = None
    num_train_steps: int = 100
    time_dim: int = 64
    prediction: str | None = None
    temperature: float = 1.0

    def __post_init__(self) -> None:
        for name in ("cond_dim", "action_dim", "horizon", "width", "num_train_steps", "time_dim"):
            _check_int(name, getattr(self, name), minimum=1)
        _check_int("depth", self.depth, minimum=0)
        if self.time_dim % 2:
            raise ValueError(f"time_dim must be even, got {self.time_dim}")
        if self.objective not in OBJECTIVES:
            raise ValueError(
                f"unknown objective {self.objective!r}; valid: {', '.join(OBJECTIVES)}"
            )
        valid = SAMPLERS_OF[self.objective]
        if self.objective == "flow":
            prediction = "data" if self.prediction is None else self.prediction
            if prediction not in FLOW_PREDICTIONS:
                raise ValueError(f"unknown flow prediction {prediction!r}; valid: "
                                 f"{', '.join(FLOW_PREDICTIONS)}")  # fmt: skip
            object.__setattr__(self, "prediction", prediction)
        elif self.prediction is not None:
            raise ValueError(f"prediction applies to flow only, not {self.objective!r}")
        object.__setattr__(self, "temperature", _check_temperature(self.temperature))
        if self.objective == "regression":
            if self.sampler is not None or self.steps is not None or self.temperature != 1.0:
                raise ValueError("a regression head has no sampler, steps or temperature; "
                                 "leave them at their defaults")
            return
        sampler = valid[0] if self.sampler is None else self.sampler
        if sampler not in valid:
            raise ValueError(
                f"unknown sampler {sampler!r} for objective {self.objective!r}; "
                f"valid: {', '.join(valid)}"
            )
        object.__setattr__(self, "sampler", sampler)
        steps = _default_steps(sampler, self.num_train_steps) if self.steps is None else self.steps
        _check_steps(steps, sampler, self.num_train_steps)
        object.__setattr__(self, "steps", steps)


def _check_int(name: str, value: object, minimum: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def _check_temperature(value: object) -> float:
    """The initial-noise scale as a float in [0, 1], or a ValueError naming the value."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ValueError(f"temperature must be a number in [0, 1], got {value!r}")
    return float(value)


def _check_steps(steps: object, sampler: str, num_train_steps: int) -> None:
    _check_int("steps", steps, minimum=1)
    if sampler == "ddpm" and steps != num_train_steps:
        raise ValueError(
            f"the ddpm sampler runs all num_train_steps={num_train_steps} steps, got steps={steps}"
        )
    if sampler == "ddim" and steps > num_train_steps:
        raise ValueError(f"ddim steps must be <= num_train_steps={num_train_steps}, got {steps}")


class ActionHead(nn.Module, ABC):
    """Base of the heads: config, input checks, `forward == sample`, save / load."""

    config: HeadConfig

    @property
    def cond_dim(self) -> int:
        return self.config.cond_dim

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def _check_cond(self, cond: torch.Tensor) -> torch.Tensor:
        cond = check_tensor("cond", cond, ("B", self.cond_dim))
        return cond.to(self.dtype)

    def _check_action(self, action: torch.Tensor, batch: int) -> torch.Tensor:
        action = check_tensor("action", action, (batch, self.horizon, self.action_dim))
        return action.to(self.dtype).flatten(1)

    @property
    def dtype(self) -> torch.dtype:
        """The floating dtype of the parameters; inputs are cast to it."""
        return next(self.parameters()).dtype

    @abstractmethod
    def loss(
        self, cond: torch.Tensor, action: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Training loss (scalar) for cond (B, C) and clean actions (B, H, D)."""

    @abstractmethod
    def sample(
        self,
        cond: torch.Tensor,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Actions (B, H, D) in [-1, 1] for cond (B, C)."""

    def forward(self, cond: torch.Tensor) -> torch.Tensor:
        """Same as `sample(cond)` with the default steps: cond (B, C) -> (B, H, D)."""
        return self.sample(cond)

    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write <stem>.safetensors (the state dict) and <stem>.json (the config)."""
        meta = {"format": CHECKPOINT_FORMAT, "config": self.config.to_dict()}
        return save_checkpoint(path, self.state_dict(), meta)

    @classmethod
    def load(cls: type[H], path: str | os.PathLike) -> H:
        """Rebuild a head saved by `save` (on CPU, in the dtype it was saved in)."""
        tensors, meta = load_checkpoint(path)
        if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
            got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise ValueError(f"{path} is not a head checkpoint ({CHECKPOINT_FORMAT}), got {got!r}")
        head = build_head(HeadConfig.from_dict(meta["config"]))
        if not isinstance(head, cls):
            raise TypeError(f"{path} holds a {type(head).__name__}, not a {cls.__name__}")
        dtypes = {t.dtype for t in tensors.values() if t.is_floating_point()}
        if len(dtypes) == 1:
            head.to(dtypes.pop())
        load_state_dict_strict(head, tensors)
        return head


class DiffusionHead(ActionHead):
    """A conditional generative head (paper section III.C-III.E).

    objective="flow" (paper Algorithm 1): t ~ U(0, 1), z_t = t x + (1 - t) eps, the denoiser
    regresses the velocity x - eps; sampling integrates it with `steps` Euler steps (default 4).
    objective="ddpm": cosine schedule with K = num_train_steps (100) steps, epsilon prediction;
    sampler "ddim" (eta = 0, trailing spacing, default 10 steps) or "ddpm" (ancestral, all K).
    Both clip the result to [-1, 1] (DDPM also clips its x0 prediction at every step).

    Shapes: cond (B, C) -> action (B, H, D), with C = cond_dim, H = horizon, D = action_dim.
    """

    def __init__(
        self,
        cond_dim: int,
        action_dim: int = 8,
        horizon: int = 1,
        *,
        objective: str = "flow",
        width: int = 256,
        depth: int = 3,
        steps: int | None = None,
        sampler: str | None = None,
        num_train_steps: int = 100,
        time_dim: int = 64,
        prediction: str | None = None,
        temperature: float = 1.0,
    ) -> None:
        super().__init__()
        config = HeadConfig(
            cond_dim, action_dim, horizon, objective, width, depth, steps, sampler,
            num_train_steps, time_dim, prediction, temperature,
        )  # fmt: skip
        if config.objective == "regression":
            raise ValueError("objective 'regression' is RegressionHead; valid here: flow, ddpm")
        self.config = config
        flat = horizon * action_dim
        self.denoiser = Denoiser(flat, cond_dim, width, depth, time_dim)
        self.schedule = CosineSchedule(num_train_steps) if objective == "ddpm" else None

    def loss(
        self, cond: torch.Tensor, action: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Mean squared error of the velocity (flow) or noise (ddpm) prediction.

        cond (B, C), action (B, H, D) clean targets in [-1, 1]; `generator` draws t and eps.
        """
        cond = self._check_cond(cond)
        x = self._check_action(action, cond.shape[0])
        B = x.shape[0]
        eps = torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
        if self.schedule is None:
            t = torch.rand(B, generator=generator, dtype=x.dtype, device=x.device)
            pred = self.denoiser(flow_interpolate(x, eps, t), t, cond)
            return F.mse_loss(pred, x if self.config.prediction == "data" else x - eps)
        K = self.schedule.num_steps
        k = torch.randint(0, K, (B,), generator=generator, device=x.device)
        a_k = self.schedule.add_noise(x, eps, k)
        return F.mse_loss(self.denoiser(a_k, k.to(x.dtype) / K, cond), eps)

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        *,
        sampler: str | None = None,
        temperature: float | None = None,
    ) -> torch.Tensor:
        """Draw one action chunk per condition: cond (B, C) -> (B, H, D) in [-1, 1].

        steps: None = the config's steps for the config's sampler (else that sampler's default).
        generator: draws the initial noise (and the DDPM per-step noise); None = global RNG.
        sampler: "euler" (flow); "ddim" | "ddpm" (ddpm); None = the config's.
        temperature: scale of the initial noise, in [0, 1]; None = the config's (default 1).
            1 samples the learned distribution; 0 starts every draw from z = 0.
        """
        cfg = self.config
        sampler = cfg.sampler if sampler is None else sampler
        if sampler not in SAMPLERS_OF[cfg.objective]:
            valid = ", ".join(SAMPLERS_OF[cfg.objective])
            raise ValueError(f"unknown sampler {sampler!r} for {cfg.objective}; valid: {valid}")
        if steps is None:
            steps = cfg.steps if sampler == cfg.sampler else None
            steps = _default_steps(sampler, cfg.num_train_steps) if steps is None else steps
        _check_steps(steps, sampler, cfg.num_train_steps)
        temperature = cfg.temperature if temperature is None else _check_temperature(temperature)
        cond = self._check_cond(cond)
        B, dtype, device = cond.shape[0], cond.dtype, cond.device
        z = torch.randn(B, cfg.horizon * cfg.action_dim, generator=generator, dtype=dtype,
                        device=device)  # fmt: skip
        if temperature != 1.0:  # the default samples with no extra op
            z.mul_(temperature)
        den = self.denoiser
        if self.schedule is None:
            c, w, temb = den.prepare(cond, flow_times(steps).to(device, dtype))
            if cfg.prediction == "data":  # v = (x_hat - z) / (1 - t_i), t_i = i / steps
                def velocity(z, i):
                    return (den.step(z, c, w, temb[i]) - z).mul_(steps / (steps - i))
            else:
                def velocity(z, i):
                    return den.step(z, c, w, temb[i])
            z = euler_integrate(velocity, z, steps)
        else:
            coef = self.schedule.coefficients(sampler, steps)
            t = torch.tensor(coef.k, dtype=dtype, device=device) / cfg.num_train_steps
            c, w, temb = den.prepare(cond, t)
            noise = None
            if sampler == "ddpm":
                noise = torch.randn((steps, *z.shape), generator=generator, dtype=dtype,
                                    device=device)  # fmt: skip
            z = ddpm_denoise(lambda a, i: den.step(a, c, w, temb[i]), z, coef, noise)
        return z.clamp_(-1.0, 1.0).view(B, cfg.horizon, cfg.action_dim)


class RegressionHead(ActionHead):
    """The regression baseline: the same trunk, no time embedding, no noisy-action input.

    loss = MSE between the prediction and the action; `sample` returns the prediction clipped
    to [-1, 1] (deterministic: `generator` is accepted for interface parity and unused).
    Shapes: cond (B, C) -> action (B, H, D).
    """

    def __init__(
        self,
        cond_dim: int,
        action_dim: int = 8,
        horizon: int = 1,
        *,
        width: int = 256,
        depth: int = 3,
    ) -> None:
        super().__init__()
        self.config = HeadConfig(
            cond_dim, action_dim, horizon, objective="regression", width=width, depth=depth
        )
        self.trunk = RegressionTrunk(horizon * action_dim, cond_dim, width, depth)

    def loss(
        self, cond: torch.Tensor, action: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """MSE in action space: cond (B, C), action (B, H, D) -> scalar."""
        cond = self._check_cond(cond)
        return F.mse_loss(self.trunk(cond), self._check_action(action, cond.shape[0]))

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The prediction clipped to [-1, 1]: cond (B, C) -> (B, H, D)."""
        if steps is not None:
            raise ValueError(f"a RegressionHead takes no sampling steps, got steps={steps}")
        cond = self._check_cond(cond)
        pred = self.trunk(cond).clamp_(-1.0, 1.0)
        return pred.view(cond.shape[0], self.horizon, self.action_dim)


def build_head(config: HeadConfig) -> ActionHead:
    """The head a config describes: RegressionHead for "regression", else DiffusionHead."""
    if not isinstance(config, HeadConfig):
        raise TypeError(f"build_head needs a HeadConfig, got {type(config).__name__}")
    c = config
    if c.objective == "regression":
        return RegressionHead(c.cond_dim, c.action_dim, c.horizon, width=c.width, depth=c.depth)
    return DiffusionHead(
        c.cond_dim, c.action_dim, c.horizon, objective=c.objective, width=c.width,
        depth=c.depth, steps=c.steps, sampler=c.sampler, num_train_steps=c.num_train_steps,
        time_dim=c.time_dim, prediction=c.prediction, temperature=c.temperature,
    )  # fmt: skip
