"""`TrainConfig`: one validated description of a training run, saved next to its results."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from diffhead._checks import MAX_OBS, check_size
from diffhead.adapters import DECODERS, ENCODERS
from diffhead.backbones.corners import ROTATION_ERRORS
from diffhead.control import IMAGE_ONLY
from diffhead.heads import DIFFUSION_OBJECTIVES, HeadConfig, check_prediction
from diffhead.sim.observation import check_observation, legacy_observation
from diffhead.sim.sampling import SAMPLING_SETS

from .base import RunConfig

__all__ = [
    "OBJECTIVES",
    "TrainConfig",
]

OBJECTIVES = DIFFUSION_OBJECTIVES
"""The `objective` choices of a diffusion head (the sampler table's)."""


@dataclass(frozen=True)
class TrainConfig(RunConfig):
    """A training run (online by default, paper Algorithm 1; `static=True` for the baseline).

    Budget: `frames` labelled frames are collected in total (online: while the student acts;
    static: once, with the expert driving). Online, a gradient step is taken every
    `frames_per_update` frames after `warmup_frames`; static, `epochs` passes over the dataset.
    Evaluation during training uses `eval_seed` (a validation seed), never the tables' seed 0.
    A checkpoint is committed every `checkpoint_every` frames, so a killed run that is rerun
    loses at most that much work (a few minutes at the presets' budget on a CPU).
    `observation` is what the student sees while collecting and validating (an observation
    model name, `diffhead.sim.observation`); its labels always come from the true state.
    `sampling`: one set ("A") or several mixed ("ABC": env i draws from the i-th set mod 3).
    `estimate_pose` (with `with_pose`): the pose input is estimated by PnP from the observed
    corners of both views and the training board (`CornerEncoder(pose_points=...)`), so the
    policy reads nothing privileged; otherwise `with_pose` reads the true pose.
    `with_pose_error` (with `with_pose`): the pose's error decoupled into direction and
    log-magnitude features too (`CornerEncoder(with_pose_error=True)`), with the rotation's
    magnitude `rotation_error` ("angle" or "sin", `CornerEncoder`'s rotation_error).
    `init`: a checkpoint (path or shipped name) of the same architecture to start from
    (fine-tuning; the frame budget counts only this run's frames).
    `hard_turns`: the probability that a training episode's goal is redrawn until it is turned
    more than 150 deg from the start (`ServoEnv(hard_turns=)`); validation keeps the sets'
    own distribution.
    `observed_teacher_radius` (metres, 0: off): training states truly closer than this to their
    goal are labelled by the expert law on the PnP estimate of the observed corners, the
    labels `pnp-hybrid` would give, instead of the true state (`Collector`).
    `residual`: None, or an image-only controller ("pnp-hybrid", "pnp-pbvs") whose twist the
    policy adds to its network's (`ServoPolicy(residual=...)`); the network is then trained on
    the expert's chunk minus that law's. Online runs only.
    `corner_filter`: None, or the settings of the policy's corner filter
    (`ServoPolicy.corner_filter`, e.g. `{"latency": 1}` for a camera a frame late): the student
    then collects, learns and validates on the corners filtered over frames, as it will act.
    Online runs of one frame (`n_obs` 1) only.
    `workers`: collector workers, Ray actors each with its own `num_envs` envs and a policy
    copy, feeding the learner here (`diffhead.train.distributed`; the `distributed` extra);
    0 (default): the in-process loop, which needs no Ray. `address`: the Ray cluster to run
    them on (e.g. "auto" or "10.0.0.5:6379", what `ray start --head` prints); None: a local
    Ray instance started for the run and shut down at its end. Neither says what is trained,
    so a run resumes under other values of them (`EXECUTION_FIELDS`); see docs/distributed.md
    for what stays exact with workers.
    """

    backbone: str = "corners"
    head: str = "diffusion"
    objective: str = HeadConfig.objective
    with_pose: bool = False
    estimate_pose: bool = False
    with_pose_error: bool = False
    rotation_error: str = ROTATION_ERRORS[0]
    with_error: bool = True
    prediction: str | None = None
    static: bool = False
    frames: int = 1_000_000
    sampling: str = "A"
    num_envs: int = 64
    n_obs: int = 1
    horizon: int = 8
    n_act: int | None = None
    width: int = 256
    depth: int = 3
    steps: int | None = None
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-6
    lr_warmup: int = 500
    ema_decay: float | None = 0.999
    frames_per_update: int = 64
    warmup_frames: int = 10_000
    epochs: int = 10
    expert_fraction: float = 0.1
    buffer_capacity: int = 1_000_000
    observation: str = "exact"
    init: str | None = None
    sync_every: int = 10
    log_every: int = 20_000
    eval_every: int = 100_000
    eval_trials: int = 50
    eval_seed: int = 1
    checkpoint_every: int = 50_000
    seed: int = 0
    hard_turns: float = 0.0
    observed_teacher_radius: float = 0.0
    residual: str | None = None
    corner_filter: dict | None = None
    workers: int = 0
    address: str | None = None

    NETWORK_FIELDS: ClassVar[tuple[str, ...]] = (
        "backbone",
        "head",
        "objective",
        "with_pose",
        "estimate_pose",
        "with_pose_error",
        "rotation_error",
        "with_error",
        "prediction",
        "width",
        "depth",
        "steps",
        "init",
        "residual",
        "corner_filter",
    )
    """The fields that describe the policy: its network, residual law and corner filter
    (`train(policy, config)` refuses them; horizon, n_obs and n_act come from the policy)."""
    POSITIVE_INTS = RunConfig.POSITIVE_INTS + (
        "n_obs",
        "horizon",
        "batch_size",
        "frames_per_update",
        "epochs",
        "buffer_capacity",
        "sync_every",
    )
    NON_NEGATIVE = RunConfig.NON_NEGATIVE + ("warmup_frames", "lr_warmup", "workers")
    EXECUTION_FIELDS = ("workers", "address")

    def __post_init__(self) -> None:
        self.check()  # types, the shared fields, ints >= 1, numbers >= 0 (RunConfig)
        check_size("n_obs", self.n_obs, 1, MAX_OBS)  # the encoder's bound, named here
        for name, valid in (
            ("backbone", ENCODERS.backbones("online")),
            ("head", DECODERS.names("online")),
            ("objective", OBJECTIVES),
        ):
            if getattr(self, name) not in valid:
                raise ValueError(
                    f"unknown {name} {getattr(self, name)!r}; valid: {', '.join(valid)}"
                )
        if self.n_act is not None and not 1 <= self.n_act <= self.horizon:
            raise ValueError(f"n_act must be in [1, horizon={self.horizon}], got {self.n_act}")
        if self.prediction is not None:
            if self.head != "diffusion":
                raise ValueError("prediction applies to the diffusion head only")
            check_prediction(self.objective, self.prediction)
        if self.warmup_frames >= self.frames and not self.static:
            raise ValueError(f"warmup_frames must be in [0, frames), got {self.warmup_frames}")
        if (
            not self.sampling
            or any(c not in SAMPLING_SETS for c in self.sampling)
            or len(set(self.sampling)) != len(self.sampling)
        ):
            raise ValueError(
                f"sampling must name sets of {', '.join(SAMPLING_SETS)} (one, or "
                f"several mixed, e.g. 'ABC'), got {self.sampling!r}"
            )
        check_observation(self.observation)
        if self.rotation_error not in ROTATION_ERRORS:
            raise ValueError(
                f"unknown rotation_error {self.rotation_error!r}; valid: "
                f"{', '.join(ROTATION_ERRORS)}"
            )
        if not 0.0 <= self.hard_turns < 1.0:
            raise ValueError(f"hard_turns must be a probability in [0, 1), got {self.hard_turns}")
        radius = self.observed_teacher_radius
        if not (math.isfinite(radius) and radius >= 0):
            raise ValueError(f"observed_teacher_radius must be metres >= 0, got {radius}")
        if self.residual is not None:
            if self.residual not in IMAGE_ONLY:
                raise ValueError(
                    f"unknown residual {self.residual!r}; valid: None, {', '.join(IMAGE_ONLY)}"
                )
            if self.static:
                raise ValueError("residual applies to online runs only (the student adds the law)")
        if self.corner_filter is not None:
            if not isinstance(self.corner_filter, dict):
                raise ValueError(
                    f"corner_filter must be None or a dict of CornerFilter settings, got "
                    f"{self.corner_filter!r}"
                )
            if self.static or self.n_obs != 1:
                raise ValueError(
                    "corner_filter applies to online runs of one frame (n_obs 1) only: the "
                    "filter runs in the student's loop, one frame per step"
                )
            from diffhead.control.filtered import CornerFilter

            CornerFilter(None, **self.corner_filter)  # a ValueError naming a bad setting
        for flag in ("estimate_pose", "with_pose_error"):
            if getattr(self, flag) and not self.with_pose:
                raise ValueError(f"{flag} applies to with_pose runs only")
        if self.init is not None and not self.init:
            raise ValueError(f"init must be a checkpoint path or name, got {self.init!r}")
        if self.workers and self.static:
            raise ValueError(
                "workers applies to online runs only (a static run collects its dataset once, "
                "in process)"
            )
        if self.address is not None and (not self.workers or not self.address.strip()):
            raise ValueError(
                f"address names the Ray cluster of the collector workers: it needs workers >= 1 "
                f"and a non-empty address, got address={self.address!r}, workers={self.workers}"
            )

    @property
    def total_updates(self) -> int:
        """Gradient steps of the whole run (sets the LR schedule)."""
        if self.static:
            return max(1, self.epochs * self.frames // self.batch_size)
        return max(1, (self.frames - self.warmup_frames) // self.frames_per_update)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """Strict, as every config; a run saved before observation models existed recorded
        `pixel_noise` (std px, current corners only), read as the model that reproduces it,
        and a pose-error run saved before `rotation_error` existed used the sine."""
        if "pixel_noise" in d:
            d = dict(d)
            d.setdefault("observation", legacy_observation(d.pop("pixel_noise")))
        if isinstance(d, dict) and d.get("with_pose_error") and "rotation_error" not in d:
            d = {**d, "rotation_error": "sin"}
        return super().from_dict(d)
