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

Initialization (`init`): "scratch", "cns-encoder" or "cns". "cns-encoder" starts both arms
from the official CNS encoder + backbone with a freshly initialized decoder (GraphVS's two
MLPs, GraphDiffVS's diffusion head): the shipped Table III pair uses it, so the arms differ
only in the decoder and its loss. "cns" also keeps CNS's trained GraphVS decoder while
GraphDiffVS's head starts from random: a head start for one arm, kept for using the CNS net as
it was released. "scratch" is fair too, but at the budgets this machine allows random init
leaves both arms far from servoing (a probe's figures are in the README).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from diffhead._config import DictConfig, check_fields
from diffhead.adapters import ENCODERS, ServoPolicy, graphdiffvs, graphvs_policy, obs_to_tensors
from diffhead.backbones.graphvs import GraphVS
from diffhead.control import HYBRID_IMAGE_WEIGHT, hybrid_points, pbvs_pose
from diffhead.obs import ServoObs
from diffhead.sim import BOARD_PRESETS, ServoEnv

from .collect import SUCCESS_RE, SUCCESS_TE
from .learn import Learner
from .runlog import RunFolder, next_boundary

TEACHERS = ("pbvs", "hybrid")
INITS = ("scratch", "cns-encoder", "cns")
TEACHER_GAIN = 1.0
"""1/s. CNS's teacher is v = -R^T t, w = -theta u (gain 1), linear part / d; the CNS weights
output that magnitude. At our dt = 0.05 s it shrinks the error 5% per step: a Set-C start
(<= ~2.5 m) is under 1 cm in ~110 of the 200 steps, and the normalized magnitudes stay inside
the codec's default [1e-4, 5] (|v|/d <= 4.1, |w| <= pi on Sets A, B, C)."""


@dataclass(frozen=True)
class SequenceConfig(DictConfig):
    """A sequence-training run (validated; saved next to its results).

    frames: labelled frames (env steps x envs) in total; `num_envs` envs are split evenly over
    the `sampling` sets; one gradient step per `tbptt` control steps. `teacher`: "pbvs" (CNS's
    straight-line PBVS, `pbvs_pose`) or "hybrid" (the visibility-keeping DiffusionVS expert,
    `hybrid_points`), both at `gain`, linear part / d (`teacher_twist`). Validation evaluates the
    EMA policy on `eval_trials` episodes of every training set with `eval_seed` (never the
    tables' seed 0). Env seeds derive from `seed` and are offset from 0.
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

    def __post_init__(self) -> None:
        if isinstance(self.sampling, (list, tuple)):
            object.__setattr__(self, "sampling", tuple(self.sampling))
        check_fields(self)  # types, finite floats, no fractional ints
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
            raise ValueError(
                f"init={self.init!r} needs init_weights, the path of cns_state_dict.pth"
            )
        if not self.sampling or not set(self.sampling) <= {"A", "B", "C"}:
            raise ValueError(f"sampling must name sets among A, B, C, got {self.sampling}")
        for name in (
            "frames",
            "num_envs",
            "tbptt",
            "hidden",
            "width",
            "eval_every",
            "eval_trials",
            "log_every",
            "checkpoint_every",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if self.num_envs % len(self.sampling):
            raise ValueError(
                f"num_envs={self.num_envs} must split evenly over the "
                f"{len(self.sampling)} sets {self.sampling}"
            )
        if not 0.0 <= self.expert_fraction <= 1.0:
            raise ValueError(f"expert_fraction must be in [0, 1], got {self.expert_fraction}")
        for name in ("gain", "lr", "grad_clip"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("warmup", "depth", "weight_decay", "eval_seed", "seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be None or an int >= 1, got {self.steps}")
        if self.ema_decay is not None and not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1) or None, got {self.ema_decay}")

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
        return hybrid_points(obs.points, obs.points_star, gain, HYBRID_IMAGE_WEIGHT)
    raise ValueError(f"unknown teacher {teacher!r}; valid: {', '.join(TEACHERS)}")


def build_graph_net(cfg: SequenceConfig) -> GraphVS:
    """GraphVS, or GraphDiffVS (`graphdiffvs`), initialized per `cfg.init` (seeded)."""
    torch.manual_seed(cfg.seed)
    # Built first for every backbone and init: its draws from the seeded RNG are part of how the
    # shipped runs' initial weights were made (a GraphDiffVS head is drawn after them).
    fresh = GraphVS(cfg.hidden)
    if cfg.backbone == "graphdiffvs":
        steps = {} if cfg.steps is None else {"steps": cfg.steps}
        fresh = graphdiffvs(cfg.hidden, width=cfg.width, depth=cfg.depth, **steps)
    if cfg.init == "scratch":
        return fresh
    if cfg.hidden != 128:
        raise ValueError(f"the CNS weights have hidden 128, the config asks {cfg.hidden}")
    cns = GraphVS.from_cns_state_dict(cfg.init_weights)
    if cfg.init == "cns" and cfg.backbone == "graphvs":
        return cns
    fresh.encoder.load_state_dict(cns.encoder.state_dict())
    return fresh


def build_graph_policy(cfg: SequenceConfig) -> ServoPolicy:
    """The untrained ServoPolicy of a config (board = the config's board preset)."""
    return graphvs_policy(
        build_graph_net(cfg),
        board=BOARD_PRESETS[cfg.board].to_dict(),
        seed=cfg.seed,
        meta={"train": cfg.to_dict()},
    )


class SetMixEnv:
    """Several ServoEnvs (one per sampling set) stepped as one batch: envs are ordered set by
    set, `per_set` each. Same reset(mask)/step(twist) interface as ServoEnv."""

    def __init__(self, sets: tuple[str, ...], per_set: int, board: str, seed: int) -> None:
        self.envs = [
            ServoEnv(per_set, s, board=board, seed=seed + 7919 * k) for k, s in enumerate(sets)
        ]
        self.per_set, self.num_envs = per_set, per_set * len(sets)

    def _split(self, a: np.ndarray) -> list[np.ndarray]:
        return [a[k * self.per_set : (k + 1) * self.per_set] for k in range(len(self.envs))]

    def reset(self, mask: np.ndarray | None = None) -> ServoObs:
        masks = [None] * len(self.envs) if mask is None else self._split(mask)
        return _cat(
            [
                e.reset(mask=m) if m is None or m.any() else e.observe()
                for e, m in zip(self.envs, masks, strict=True)
            ]
        )

    def step(self, twist: np.ndarray) -> tuple[ServoObs, dict[str, np.ndarray]]:
        out = [e.step(t) for e, t in zip(self.envs, self._split(twist), strict=True)]
        info = {k: np.concatenate([i[k] for _, i in out]) for k in out[0][1]}
        return _cat([o for o, _ in out]), info


def _cat(parts: list[ServoObs]) -> ServoObs:
    return ServoObs(
        **{
            f.name: np.concatenate([getattr(p, f.name) for p in parts])
            for f in dataclasses.fields(ServoObs)
        }
    )


class SequenceRun:
    """One sequence-training run in a folder (resumes what is there)."""

    def __init__(self, cfg: SequenceConfig, out: str | Path, *, progress: bool = True) -> None:
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        self.folder = RunFolder(self.out)  # locked until train() ends or close()
        self.policy = build_graph_policy(cfg)
        self.learner = Learner(
            self.policy,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            warmup=cfg.warmup,
            total_updates=cfg.total_updates,
            grad_clip=cfg.grad_clip,
            ema_decay=cfg.ema_decay,
        )
        self.frames, self.rows = 0, []
        self.losses: list[float] = []  # since the last log row
        self.episodes = self.successes = 0  # training episodes so far
        self.started = time.perf_counter()
        try:
            self.resumed = self._resume()
        except BaseException:
            self.folder.close()
            raise
        if progress and self.resumed is not None:
            print(f"resuming {self.out} at frame {self.frames} of {cfg.frames}", file=sys.stderr)

    def train(self) -> ServoPolicy:
        """Run to the end of the frame budget; returns the published (EMA) policy, saved. The
        run folder's lock is released when this returns or raises."""
        try:
            while not self._segment():
                self._save_resume()
            return self.finish()
        finally:
            self.close()

    def close(self) -> None:
        """Release the run folder's lock."""
        self.folder.close()

    def _segment(self) -> bool:
        """Train from here to the next checkpoint boundary or the end of the budget, from fresh
        envs, episodes, memory and generators seeded by the frame count; True at the end."""
        cfg = self.cfg
        enc, dec = self.policy.encoder, self.policy.decoder
        seed = 1000 * cfg.seed + self.frames + 1
        env = SetMixEnv(cfg.sampling, cfg.num_envs // len(cfg.sampling), cfg.board, seed)
        rng = np.random.default_rng(seed)
        gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        obs, state = env.reset(), None
        by_expert = rng.random(env.num_envs) < cfg.expert_fraction
        next_log, next_eval, next_ckpt = (
            next_boundary(self.frames, e)
            for e in (cfg.log_every, cfg.eval_every, cfg.checkpoint_every)
        )
        bar = tqdm(
            total=cfg.frames,
            initial=min(self.frames, cfg.frames),
            unit_scale=True,
            desc=f"{cfg.backbone} frames",
            disable=not self.progress,
        )
        self.policy.train()
        done = self.frames >= cfg.frames or self.learner.updates >= cfg.total_updates
        while not done:
            loss = torch.zeros(())
            for _ in range(cfg.tbptt):
                x = obs_to_tensors(obs)
                feature, state = enc(x, state)
                scale = enc.twist_scale(x).to(feature)
                teacher = teacher_twist(obs, cfg.teacher, cfg.gain)
                loss = loss + dec.loss(feature, torch.as_tensor(teacher).to(feature) / scale)
                with torch.no_grad():
                    f = feature.detach()
                    own = dec.sample(f, generator=gen)[:, 0] if hasattr(dec, "sample") else dec(f)
                twist = np.where(by_expert[:, None], teacher, (own * scale).double().numpy())
                obs, info = env.step(twist)
                success = (info["te"] < SUCCESS_TE) & (info["re"] < SUCCESS_RE)
                restart = info["done"] | success
                if restart.any():
                    self.episodes += int(restart.sum())
                    self.successes += int(success.sum())
                    obs = env.reset(mask=restart)
                    state = enc.reset_state(state, torch.from_numpy(restart))
                    by_expert[restart] = rng.random(int(restart.sum())) < cfg.expert_fraction
            self.losses.append(self.learner.step(loss))
            state = state.detach()
            self.frames += cfg.frames_per_update
            bar.update(cfg.frames_per_update)
            done = self.frames >= cfg.frames or self.learner.updates >= cfg.total_updates
            if self.frames >= next_log or done:
                evaluate_now = self.frames >= next_eval or done
                row = self._row(evaluate_now)
                bar.set_postfix(
                    {
                        k: round(v, 3)
                        for k, v in row.items()
                        if k == "loss" or k.startswith("val_sr_")
                    }
                )
                next_log = next_boundary(self.frames, cfg.log_every)
                if evaluate_now:
                    next_eval = next_boundary(self.frames, cfg.eval_every)
            if self.frames >= next_ckpt and not done:
                break
        bar.close()
        return done

    # ---- logging, validation, checkpoints ------------------------------------------------------
    def validate(self) -> dict:
        """SR (TE < 1 cm, RE < 1 deg) of the EMA policy per training set, on `eval_seed`."""
        from diffhead.bench import evaluate

        out = {}
        for s in self.cfg.sampling:
            report = evaluate(
                self.learner.published(),
                s,
                trials=self.cfg.eval_trials,
                seed=self.cfg.eval_seed,
                progress=False,
            )
            out[f"val_sr_{s}"] = report.sr
            out[f"val_te_mean_all_{s}"] = report.te_mean_all
        return out

    def _row(self, evaluate_now: bool) -> dict:
        """Append a log row (loss averaged since the last row) and rewrite the log files."""
        elapsed = time.perf_counter() - self.started
        row = {
            "frames": self.frames,
            "updates": self.learner.updates,
            "loss": float(np.mean(self.losses)) if self.losses else math.nan,
            "lr": self.learner.lr_at(self.learner.updates),
            "frames_per_s": self.frames / max(elapsed, 1e-9),
            "elapsed_s": elapsed,
            "train_episode_success": self.successes / max(self.episodes, 1),
        }
        if evaluate_now:
            row.update(self.validate())
        self.rows.append(row)
        self.losses = []
        self.folder.write_log(self.cfg.to_dict(), self.rows)
        return row

    def _save_resume(self) -> None:
        """Commit a checkpoint: learner, counters, rows and the pending losses."""
        state = {
            "frames": self.frames,
            "rows": self.rows,
            "losses": self.losses,
            "episodes": self.episodes,
            "successes": self.successes,
            "elapsed_s": time.perf_counter() - self.started,
        }
        self.folder.commit(self.learner, self.cfg.to_dict(), state)

    def _resume(self) -> int | None:
        """Restore the last committed checkpoint; returns its frame count (None: fresh run)."""
        state = self.folder.load(self.learner, self.cfg.to_dict())
        if state is None:
            return None
        self.frames, self.rows = int(state["frames"]), list(state["rows"])
        self.losses = [float(x) for x in state["losses"]]
        self.episodes, self.successes = int(state["episodes"]), int(state["successes"])
        self.started -= float(state["elapsed_s"])
        return self.frames

    def finish(self) -> ServoPolicy:
        """Commit the final state, then publish the policy (in that order: see runlog)."""
        self._save_resume()
        return self.folder.publish(self.learner, self.cfg.to_dict(), self.rows)


def train_sequence(cfg: SequenceConfig, out: str | Path, *, progress: bool = True) -> ServoPolicy:
    """Train GraphVS or GraphDiffVS per `cfg` into folder `out` (resuming); returns the policy."""
    return SequenceRun(cfg, out, progress=progress).train()
