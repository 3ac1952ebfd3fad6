"""Online (paper Algorithm 1) and static training runs, with logs, checkpoints and resume.

A run writes into its output folder:
    policy.safetensors / policy.json   the published weights (EMA) + config, loadable with
                                       `ServoPolicy.load(out / "policy")`
    log.json, log.csv                  the TrainConfig and one row per log interval: frames,
                                       updates, loss, frames/s, validation SR
    resume/                            learner + optimizer + replay buffer + counters; a killed
                                       run started again with the same folder continues from it
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from diffhead.adapters import DiffusionDecoder, RegressionDecoder, ServoPolicy
from diffhead.backbones.corners import CornerEncoder
from diffhead.heads import DiffusionHead, RegressionHead
from diffhead.sim import ServoEnv

from .buffer import ReplayBuffer
from .collect import Collector, transition_specs
from .config import TrainConfig
from .learn import Learner
from .runlog import load_resume, publish, save_resume, write_log


def build_policy(cfg: TrainConfig, n_points: int = 4) -> ServoPolicy:
    """The untrained ServoPolicy a config describes (seeded by cfg.seed)."""
    torch.manual_seed(cfg.seed)
    encoder = CornerEncoder(n_points=n_points, n_obs=cfg.n_obs, with_error=cfg.with_error,
                            with_pose=cfg.with_pose)
    if cfg.head == "diffusion":
        head = DiffusionHead(encoder.feature_dim, horizon=cfg.horizon, objective=cfg.objective,
                             width=cfg.width, depth=cfg.depth, steps=cfg.steps,
                             prediction=cfg.prediction)  # fmt: skip
        decoder = DiffusionDecoder(head)
    else:
        head = RegressionHead(encoder.feature_dim, horizon=cfg.horizon, width=cfg.width,
                              depth=cfg.depth)  # fmt: skip
        decoder = RegressionDecoder(head)
    return ServoPolicy(encoder, decoder, n_act=cfg.n_act, seed=cfg.seed,
                       meta={"train": cfg.to_dict()})  # fmt: skip


class Run:
    """One training run in a folder: online or static per `cfg.static`."""

    def __init__(self, cfg: TrainConfig, out: str | Path, *, progress: bool = True) -> None:
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        self.out.mkdir(parents=True, exist_ok=True)
        self.policy = build_policy(cfg)
        self.learner = Learner(self.policy, lr=cfg.lr, weight_decay=cfg.weight_decay,
                               warmup=cfg.lr_warmup, total_updates=cfg.total_updates,
                               ema_decay=cfg.ema_decay)  # fmt: skip
        specs = transition_specs(cfg.n_obs, 4, cfg.horizon)
        capacity = cfg.frames if cfg.static else min(cfg.buffer_capacity, cfg.frames)
        self.buffer = ReplayBuffer(capacity, specs, seed=cfg.seed)
        self.frames = 0
        self.rows: list[dict] = []
        self.started = time.perf_counter()
        self._resume()

    # ---- the two regimes ----------------------------------------------------------------------
    def train(self) -> ServoPolicy:
        """Run to the end of the budget; returns the published policy (also saved)."""
        (self._static if self.cfg.static else self._online)()
        return self.finish()

    def _collector(self, student: bool) -> Collector:
        cfg = self.cfg
        env = ServoEnv(cfg.num_envs, cfg.sampling, n_obs=cfg.n_obs, pixel_noise=cfg.pixel_noise)
        policy = copy.deepcopy(self.learner.published()).eval() if student else None
        # a resumed run starts fresh episodes from a seed that depends on where it stopped
        return Collector(env, policy, horizon=cfg.horizon, expert_fraction=cfg.expert_fraction,
                         seed=cfg.seed + self.frames)  # fmt: skip

    def _online(self) -> None:
        cfg = self.cfg
        collector = self._collector(student=True)
        bar = self._bar(cfg.frames, "online frames")
        since_log, since_eval, since_ckpt, iteration, losses = 0, 0, 0, 0, []
        while self.frames < cfg.frames:
            batch = collector.collect(1)
            self.buffer.add(batch)
            n = len(batch["expert"])
            self.frames += n
            since_log, since_eval, since_ckpt = since_log + n, since_eval + n, since_ckpt + n
            due = (self.frames - cfg.warmup_frames) // cfg.frames_per_update
            while self.learner.updates < min(due, cfg.total_updates):
                losses.append(self.learner.update(self.buffer.sample(cfg.batch_size)))
            iteration += 1
            if iteration % cfg.sync_every == 0:
                collector.load_weights(self.learner.weights())
            bar.update(n)
            if since_log >= cfg.log_every or self.frames >= cfg.frames:
                evaluate_now = since_eval >= cfg.eval_every or self.frames >= cfg.frames
                self._log(losses, bar, evaluate_now, collector)
                since_log, losses = 0, []
                since_eval = 0 if evaluate_now else since_eval
            if since_ckpt >= cfg.checkpoint_every:
                self._save_resume()
                since_ckpt = 0
        bar.close()

    def _static(self) -> None:
        cfg = self.cfg
        if self.frames < cfg.frames:  # collect the dataset once, the expert driving
            collector = self._collector(student=False)
            bar = self._bar(cfg.frames, "static dataset frames")
            while self.frames < cfg.frames:
                batch = collector.collect(1)
                keep = min(len(batch["expert"]), cfg.frames - self.frames)
                self.buffer.add({k: v[:keep] for k, v in batch.items()})
                self.frames += keep
                bar.update(keep)
            bar.close()
            self._save_resume()
        per_epoch = max(1, len(self.buffer) // cfg.batch_size)
        bar = self._bar(cfg.total_updates, f"static updates ({cfg.epochs} epochs)")
        bar.update(self.learner.updates)
        losses, order = [], None
        while self.learner.updates < cfg.total_updates:
            i = self.learner.updates % per_epoch
            if i == 0 or order is None:  # each epoch's order comes from (seed, epoch): resumable
                epoch_rng = np.random.default_rng([cfg.seed, self.learner.updates // per_epoch])
                order = epoch_rng.permutation(len(self.buffer))
            index = order[i * cfg.batch_size: (i + 1) * cfg.batch_size]
            losses.append(self.learner.update(self.buffer.gather(index)))
            bar.update(1)
            if (self.learner.updates % per_epoch == 0
                    or self.learner.updates == cfg.total_updates):  # fmt: skip
                epoch = self.learner.updates // per_epoch
                last = self.learner.updates == cfg.total_updates
                self._log(losses, bar, last or epoch % max(1, cfg.epochs // 5) == 0, None)
                losses = []
                if epoch % max(1, cfg.epochs // 5) == 0:
                    self._save_resume()
        bar.close()

    # ---- logging, evaluation, checkpoints -----------------------------------------------------
    def _bar(self, total: int, desc: str):
        return tqdm(total=total, desc=desc, disable=not self.progress, unit_scale=True,
                    initial=min(self.frames, total) if "frames" in desc else 0)  # fmt: skip

    def validate(self) -> dict:
        """SR of the published policy on `eval_trials` validation episodes (eval_seed)."""
        from diffhead.bench import evaluate

        report = evaluate(self.learner.published(), self.cfg.sampling,
                          trials=self.cfg.eval_trials, seed=self.cfg.eval_seed,
                          progress=False)  # fmt: skip
        return {"val_sr": report.sr, "val_sr_paper": report.sr_paper,
                "val_te_mean_all": report.te_mean_all, "val_re_mean_all": report.re_mean_all,
                "val_feature_losses": report.feature_losses}  # fmt: skip

    def _log(self, losses: list[float], bar, evaluate_now: bool, collector) -> None:
        elapsed = time.perf_counter() - self.started
        row = {"frames": self.frames, "updates": self.learner.updates,
               "loss": float(np.mean(losses)) if losses else None,
               "lr": self.learner.lr_at(self.learner.updates),
               "frames_per_s": self.frames / max(elapsed, 1e-9), "elapsed_s": elapsed}  # fmt: skip
        if collector is not None and collector.episodes:
            row["train_episode_success"] = collector.successes / collector.episodes
        if evaluate_now:
            row.update(self.validate())
        self.rows.append(row)
        bar.set_postfix({k: round(v, 4) for k, v in row.items()
                         if k in ("loss", "val_sr") and v is not None})  # fmt: skip
        write_log(self.out, self.cfg.to_dict(), self.rows)

    def _save_resume(self) -> None:
        (self.out / "resume").mkdir(exist_ok=True)
        self.buffer.save(self.out / "resume" / "buffer.npz")  # before the learner: see _resume
        save_resume(self.out, self.learner, self.cfg.to_dict(), self.frames, self.rows,
                    time.perf_counter() - self.started)  # fmt: skip

    def _resume(self) -> None:
        state = load_resume(self.out, self.learner, self.cfg.to_dict())
        if state is None:
            return
        self.buffer.load(self.out / "resume" / "buffer.npz")
        self.frames, self.rows = int(state["frames"]), list(state["rows"])
        self.started -= float(state["elapsed_s"])

    def finish(self) -> ServoPolicy:
        policy = publish(self.out, self.learner, self.cfg.to_dict(), self.rows)
        self._save_resume()
        return policy


def train(cfg: TrainConfig, out: str | Path, *, progress: bool = True) -> ServoPolicy:
    """Train per `cfg` into folder `out` (resuming what is there); returns the policy."""
    return Run(cfg, out, progress=progress).train()
