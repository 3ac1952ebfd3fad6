"""On-policy sequence training of recurrent servo nets (GraphVS, GraphDiffVS), as CNS trains.

Per control step every env is observed, the net (encoder with its GRU memory, then decoder)
is run once with gradients, the loss of that step is the decoder's own loss against the
teacher (the straight-line PBVS twist `control.pbvs_pose` from the true pose T_dc, linear part
divided by the distance prior d), and the net's own twist drives the env (on-policy), except in
about `expert_fraction` of the episodes (10%, drawn per episode), which the teacher drives so
that states near the goal are seen from the start. Every `tbptt` steps (truncated BPTT, 8) the
losses of the window are summed, one optimizer step is taken and the GRU memory is detached.
Episodes restart on success (TE < 1 mm and RE < 0.1 deg), feature loss or timeout; their memory
is reset (`encoder.reset_state`). GraphVS trains with its (1 - cos) + 0.1 MSE loss, GraphDiffVS
with the diffusion loss of its retrofitted decoder: same loop, frames, envs and teacher.

Acting and learning are fused here (the frame that is acted on is the frame that is learned,
through the recurrent memory), unlike `Collector`/`Learner` of the replay-buffer trainer; the
optimizer, LR schedule, EMA and resume tensors are `Learner`'s.

A run folder holds policy.safetensors/.json (the EMA weights as a ServoPolicy), log.json and
log.csv (loss, frames/s, validation SR per set on `eval_seed`) and resume/ (learner tensors and
counters, committed atomically by `runlog.RunFolder`: a killed run started again with the same
folder and config continues). Every `checkpoint_every` frames the run commits and cuts: the
envs, the episode draws, the GRU memory and the sampling generators restart from a seed of the
frame count, as a resumed run does, so resuming reproduces the uninterrupted run bit for bit.

Initialization (`init`): "scratch", "cns-encoder", "cns" or "checkpoint". "cns-encoder" starts
both arms from the official CNS encoder + backbone with a freshly initialized decoder (GraphVS's
two MLPs, GraphDiffVS's diffusion head): the shipped Table III pair uses it, so the arms differ
only in the decoder and its loss. "cns" also keeps CNS's trained GraphVS decoder while
GraphDiffVS's head starts from random: a head start for one arm, kept for using the CNS net as
it was released. "scratch" is fair too, but at the budgets this machine allows random init
leaves both arms far from servoing (a probe's figures are in docs/results.md). "checkpoint"
fine-tunes a trained diffhead policy of the same backbone (`init_weights` is its path or shipped
name, e.g. "graphvs"): the noise-aware graph pair starts from the shipped one.

`observation` is what the net sees while training and validating (an observation model of
`diffhead.sim.observation`, e.g. "detector"); the teacher's label always comes from the true
pose, as in the online trainer.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import ClassVar

import numpy as np
import torch

from diffhead.adapters import ENCODERS, ServoPolicy, graphdiffvs, graphvs_policy, obs_to_tensors
from diffhead.backbones.graphvs import GraphVS
from diffhead.control import BOARD_CLEARANCE, HYBRID_IMAGE_WEIGHT, hybrid_points, pbvs_pose
from diffhead.heads import DIFFUSION_OBJECTIVES
from diffhead.obs import ServoObs
from diffhead.sim import BOARD_PRESETS, Rollout, ServoEnv, get_sampling_set
from diffhead.sim.observation import check_observation, describe_observation

from .base import RunBase, RunConfig, start_from
from .learn import Learner

__all__ = [
    "INITS",
    "SequenceConfig",
    "SequenceRun",
    "SetBlocks",
    "TEACHERS",
    "TEACHER_GAIN",
    "build_graph_net",
    "build_graph_policy",
    "teacher_twist",
    "train_sequence",
]

TEACHERS = ("pbvs", "hybrid")
INITS = ("scratch", "cns-encoder", "cns", "checkpoint")
TEACHER_GAIN = 1.0
"""1/s. CNS's teacher is v = -R^T t, w = -theta u (gain 1), linear part / d; the CNS weights
output that magnitude. At our dt = 0.05 s it shrinks the error 5% per step: a Set-C start
(<= ~2.5 m) is under 1 cm in ~110 of the 200 steps, and the normalized magnitudes stay inside
the codec's default [1e-4, 5] (|v|/d <= 4.1, |w| <= pi on Sets A, B, C)."""


@dataclass(frozen=True)
class SequenceConfig(RunConfig):
    """A sequence-training run (validated; saved next to its results).

    frames: labelled frames (env steps x envs) in total; `num_envs` envs are split evenly over
    the `sampling` sets; one gradient step per `tbptt` control steps. `teacher`: "pbvs" (CNS's
    straight-line PBVS, `pbvs_pose`) or "hybrid" (the visibility-keeping DiffusionVS expert,
    `hybrid_points`), both at `gain`, linear part / d (`teacher_twist`). Validation evaluates the
    EMA policy on `eval_trials` episodes of every training set with `eval_seed` (never the
    tables' seed 0), the net seeing `observation` in training and validation. `init` and
    `init_weights`: the module docstring. `objective`: GraphDiffVS's diffusion objective (None:
    `graphdiffvs`'s default, flow; "mip" is the two-step iterative regression arm). Env seeds
    derive from `seed` and are offset from 0.
    """

    backbone: str = "graphvs"
    frames: int = 500_000
    sampling: tuple[str, ...] = ("A", "B", "C")
    board: str = "grid2x2"
    num_envs: int = 24
    tbptt: int = 8
    expert_fraction: float = 0.1
    gain: float = TEACHER_GAIN
    teacher: str = "pbvs"
    init: str = "scratch"
    init_weights: str | None = None
    hidden: int = 128
    width: int = 256
    depth: int = 3
    steps: int | None = None
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup: int = 100
    grad_clip: float = 1.0
    ema_decay: float | None = 0.995
    eval_every: int = 100_000
    eval_trials: int = 30
    eval_seed: int = 1
    log_every: int = 10_000
    checkpoint_every: int = 20_000
    seed: int = 1
    observation: str = "exact"
    objective: str | None = None

    NETWORK_FIELDS: ClassVar[tuple[str, ...]] = (
        "backbone",
        "init",
        "init_weights",
        "hidden",
        "width",
        "depth",
        "steps",
        "objective",
    )
    """The fields that describe the network (`train(policy, config)` refuses them)."""
    POSITIVE_INTS = RunConfig.POSITIVE_INTS + ("tbptt", "hidden")
    NON_NEGATIVE = RunConfig.NON_NEGATIVE + ("warmup",)
    POSITIVE = RunConfig.POSITIVE + ("gain", "grad_clip")

    def __post_init__(self) -> None:
        if isinstance(self.sampling, (list, tuple)):
            object.__setattr__(self, "sampling", tuple(self.sampling))
        self.check()  # types, the shared fields, ints >= 1, numbers >= 0 and > 0 (RunConfig)
        if self.backbone not in ENCODERS.backbones("sequence"):
            raise ValueError(
                f"unknown backbone {self.backbone!r}; valid: "
                f"{', '.join(ENCODERS.backbones('sequence'))}"
            )
        if self.teacher not in TEACHERS:
            raise ValueError(f"unknown teacher {self.teacher!r}; valid: {', '.join(TEACHERS)}")
        if self.init not in INITS:
            raise ValueError(f"unknown init {self.init!r}; valid: {', '.join(INITS)}")
        if self.init != "scratch" and not self.init_weights:
            what = "the path of cns_state_dict.pth"
            if self.init == "checkpoint":
                what = "a checkpoint's path or shipped name"
            raise ValueError(f"init={self.init!r} needs init_weights, {what}")
        check_observation(self.observation)
        if self.objective is not None:
            if self.backbone != "graphdiffvs":
                raise ValueError(
                    f"objective is the diffusion head's: it applies to graphdiffvs only, not "
                    f"{self.backbone}"
                )
            if self.objective not in DIFFUSION_OBJECTIVES:
                valid = ", ".join(DIFFUSION_OBJECTIVES)
                raise ValueError(f"unknown objective {self.objective!r}; valid: {valid}")
        if not self.sampling or not set(self.sampling) <= {"A", "B", "C"}:
            raise ValueError(f"sampling must name sets among A, B, C, got {self.sampling}")
        if self.num_envs % len(self.sampling):
            raise ValueError(
                f"num_envs={self.num_envs} must split evenly over the "
                f"{len(self.sampling)} sets {self.sampling}"
            )

    @property
    def frames_per_update(self) -> int:
        return self.num_envs * self.tbptt

    @property
    def total_updates(self) -> int:
        return max(1, self.frames // self.frames_per_update)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["sampling"] = list(self.sampling)
        return d


def teacher_twist(obs: ServoObs, teacher: str, gain: float) -> np.ndarray:
    """The teacher's camera twist (B, 6) (m/s, rad/s) from the true state of `obs`.

    "pbvs": straight-line PBVS on the pose (CNS's teacher). On the grid2x2 board at gain 1 it
    loses the tag itself on some episodes, a ceiling for a policy that imitates it. "hybrid":
    the visibility-keeping expert (both teachers' SR: `benchmarks/classical.py`). Its |v| / d
    can exceed the codec's default m_max = 5 at a few Set-C starts, where GraphDiffVS's label
    is clipped."""
    if teacher == "pbvs":
        return pbvs_pose(obs.pose, gain)
    if teacher == "hybrid":
        return hybrid_points(
            obs.points, obs.points_star, gain, HYBRID_IMAGE_WEIGHT, clearance=BOARD_CLEARANCE
        )
    raise ValueError(f"unknown teacher {teacher!r}; valid: {', '.join(TEACHERS)}")


def build_graph_net(cfg: SequenceConfig) -> GraphVS:
    """GraphVS, or GraphDiffVS (`graphdiffvs`), initialized per `cfg.init` (seeded)."""
    torch.manual_seed(cfg.seed)
    # Built first for every backbone and init: its draws from the seeded RNG are part of how the
    # shipped runs' initial weights were made (a GraphDiffVS head is drawn after them).
    fresh = GraphVS(cfg.hidden)
    if cfg.backbone == "graphdiffvs":
        head = {} if cfg.steps is None else {"steps": cfg.steps}
        if cfg.objective is not None:
            head["objective"] = cfg.objective
        fresh = graphdiffvs(cfg.hidden, width=cfg.width, depth=cfg.depth, **head)
    if cfg.init in ("scratch", "checkpoint"):  # a checkpoint's weights: build_graph_policy
        return fresh
    if cfg.hidden != 128:
        raise ValueError(f"the CNS weights have hidden 128, the config asks {cfg.hidden}")
    cns = GraphVS.from_cns_state_dict(cfg.init_weights)
    if cfg.init == "cns" and cfg.backbone == "graphvs":
        return cns
    fresh.encoder.load_state_dict(cns.encoder.state_dict())
    return fresh


def build_graph_policy(cfg: SequenceConfig) -> ServoPolicy:
    """The ServoPolicy a config starts from (board = the config's board preset): untrained, or
    with the weights of the checkpoint `cfg.init_weights` when `cfg.init == "checkpoint"`."""
    policy = graphvs_policy(
        build_graph_net(cfg),
        board=BOARD_PRESETS[cfg.board].to_dict(),
        seed=cfg.seed,
        meta={"train": cfg.to_dict(), "observation": describe_observation(cfg.observation)},
    )
    return start_from(policy, cfg.init_weights) if cfg.init == "checkpoint" else policy


class SetBlocks:
    """The sequence trainer's episode draw: env j of `num_envs` starts its episodes from set
    `sets[j // per_set]`, each set drawing (start, goal) pose pairs from a generator of its own
    seeded `seed + 7919 k`. This is the draw every sequence run has used (the shipped GraphVS
    and GraphDiffVS runs included), kept so that a config reproduces its run bit for bit;
    `ServoEnv(num_envs, sets)` alone interleaves the sets and shares one generator.

    `draw(mask)` -> pairs with `start`, `goal` (B, 4, 4) T_wc for `ServoEnv.reset(episodes=)`:
    fresh pairs for the envs of the (B,) bool `mask` (all when None), the identity elsewhere.
    """

    def __init__(self, sets: tuple[str, ...], env: ServoEnv, seed: int) -> None:
        self.sets = [get_sampling_set(s) for s in sets]
        self.rngs = [np.random.default_rng(seed + 7919 * k) for k in range(len(sets))]
        self.num_envs, self.per_set = env.num_envs, env.num_envs // len(sets)
        self.board, self.camera = env.board, env.camera

    def __call__(self, mask: np.ndarray | None = None) -> SimpleNamespace:
        start = np.broadcast_to(np.eye(4), (self.num_envs, 4, 4)).copy()
        goal = start.copy()
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else mask
        n = self.per_set
        for k, (sampling, rng) in enumerate(zip(self.sets, self.rngs, strict=True)):
            rows = k * n + np.flatnonzero(mask[k * n : (k + 1) * n])
            if len(rows):
                start[rows] = sampling.sample(len(rows), rng, self.board, self.camera)
                goal[rows] = sampling.sample(len(rows), rng, self.board, self.camera)
        return SimpleNamespace(start=start, goal=goal)


class SequenceRun(RunBase):
    """One sequence-training run in a folder (resumes what is there; the counters, log,
    checkpoints and resume are `RunBase`'s). It keeps no replay buffer."""

    NO_LOSS = math.nan  # its logs' layout since 0.1 (RunBase)
    ALWAYS_EPISODE_SUCCESS = True

    def _build(self) -> tuple[ServoPolicy, Learner, None]:
        cfg = self.cfg
        policy = build_graph_policy(cfg) if self.given is None else self.given
        return policy, self._learner(policy, warmup=cfg.warmup, grad_clip=cfg.grad_clip), None

    def _train(self) -> None:
        while not self._segment():
            self._save_resume()

    def _done(self) -> bool:
        return self.frames >= self.cfg.frames or self.learner.updates >= self.cfg.total_updates

    def _segment(self) -> bool:
        """Train from here to the next checkpoint boundary or the end of the budget, from fresh
        envs, episodes, memory and generators seeded by the frame count; True at the end."""
        cfg = self.cfg
        enc, dec = self.policy.encoder, self.policy.decoder
        seed = 1000 * cfg.seed + self.frames + 1
        env = ServoEnv(
            cfg.num_envs, cfg.sampling, board=cfg.board, seed=seed, observation=cfg.observation
        )
        draw = SetBlocks(cfg.sampling, env, seed)
        episodes = Rollout(env, cfg.expert_fraction, np.random.default_rng(seed), draw=draw)
        gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        obs, state = env.reset(episodes=draw()), None
        self.segment = episodes
        self._start_cadences()
        bar = self._bar(cfg.frames, f"{cfg.backbone} frames", initial=min(self.frames, cfg.frames))
        self.policy.train()
        dtype = next(self.policy.parameters()).dtype  # the frames in the net's own dtype
        done = self._done()
        while not done:
            loss = torch.zeros(())
            for _ in range(cfg.tbptt):
                x = obs_to_tensors(obs, dtype)
                feature, state = enc(x, state)
                scale = enc.twist_scale(x).to(feature)
                teacher = teacher_twist(obs, cfg.teacher, cfg.gain)
                loss = loss + dec.loss(feature, torch.as_tensor(teacher).to(feature) / scale)
                with torch.no_grad():
                    f = feature.detach()
                    own = dec.sample(f, generator=gen)[:, 0] if hasattr(dec, "sample") else dec(f)
                twist = episodes.drive(teacher, (own * scale).double().numpy())
                obs, _, restart = episodes.step(twist)
                if restart.any():
                    state = enc.reset_state(state, torch.from_numpy(restart))
            self.losses.append(self.learner.step(loss))
            state = state.detach()
            self.frames += cfg.frames_per_update
            bar.update(cfg.frames_per_update)
            done = self._done()
            self._maybe_log(bar, done)
            if self._checkpoint_due and not done:
                break
        self._end_segment()
        bar.close()
        return done

    def validate(self) -> dict:
        """SR (TE < 1 cm, RE < 1 deg) of the EMA policy per training set, on `eval_seed`, seeing
        the run's observation."""
        out = {}
        for s, report in self._evaluate_sets(self.cfg.observation).items():
            out[f"val_sr_{s}"] = report.sr
            out[f"val_te_mean_all_{s}"] = report.te_mean_all
        return out


def train_sequence(cfg: SequenceConfig, out: str | Path, *, progress: bool = True) -> ServoPolicy:
    """Train GraphVS or GraphDiffVS per `cfg` into folder `out` (resuming); returns the policy."""
    return SequenceRun(cfg, out, progress=progress).train()
