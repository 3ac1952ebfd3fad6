"""Online (paper Algorithm 1) and static training runs, with logs, checkpoints and resume.

A run writes into its output folder:
    policy.safetensors / policy.json   the published weights (EMA) + config, loadable with
                                       `ServoPolicy.load(out / "policy")`
    log.json, log.csv                  the TrainConfig and one row per log interval: frames,
                                       updates, loss, frames/s, validation SR
    resume/                            the last committed checkpoint: learner + optimizer +
                                       replay buffer + counters (`runlog.RunFolder`); a killed
                                       run started again with the same folder continues from it

Every `checkpoint_every` frames the run commits a checkpoint and cuts: collection restarts with
fresh episodes seeded by the frame count, and torch's global generator (the diffusion loss
noise) is reseeded from (seed, frames, updates). A resumed run starts at such a cut too, so it
reproduces the uninterrupted run's weights, buffer and log rows bit for bit.
"""

from __future__ import annotations

import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from diffhead.adapters import DECODERS, ENCODERS, ServoPolicy
from diffhead.sim import ServoEnv
from diffhead.sim.observation import describe_observation

from .buffer import ReplayBuffer
from .collect import Collector, transition_specs
from .config import TrainConfig
from .learn import Learner
from .runlog import RunFolder, next_boundary, segment_seed


def build_policy(cfg: TrainConfig, n_points: int = 4) -> ServoPolicy:
    """The ServoPolicy a config describes (seeded by cfg.seed): untrained, or with the weights
    of the checkpoint `cfg.init` (same architecture) to fine-tune from. The encoder and decoder
    classes are the registered `cfg.backbone` and `cfg.head`, built by their `for_training`."""
    torch.manual_seed(cfg.seed)
    encoder = ENCODERS[cfg.backbone].for_training(cfg, n_points)
    decoder = DECODERS[cfg.head].for_training(cfg, encoder.feature_dim)
    policy = ServoPolicy(
        encoder,
        decoder,
        n_act=cfg.n_act,
        seed=cfg.seed,
        meta={"train": cfg.to_dict(), "observation": describe_observation(cfg.observation)},
    )
    if cfg.init is not None:
        start = ServoPolicy.load(cfg.init)
        try:
            policy.load_state_dict(start.state_dict())
        except RuntimeError as err:
            raise ValueError(
                f"init checkpoint {cfg.init!r} does not match the architecture "
                f"this config describes: {err}"
            ) from None
    return policy


class Run:
    """One training run in a folder: online or static per `cfg.static`."""

    def __init__(self, cfg: TrainConfig, out: str | Path, *, progress: bool = True) -> None:
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        self.folder = RunFolder(self.out)  # locked until train() ends or close()
        self.policy = build_policy(cfg)
        self.learner = Learner(
            self.policy,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            warmup=cfg.lr_warmup,
            total_updates=cfg.total_updates,
            ema_decay=cfg.ema_decay,
        )
        specs = transition_specs(cfg.n_obs, 4, cfg.horizon)
        capacity = cfg.frames if cfg.static else min(cfg.buffer_capacity, cfg.frames)
        self.buffer = ReplayBuffer(capacity, specs, seed=cfg.seed)
        self.frames = 0
        self.rows: list[dict] = []
        self.losses: list[float] = []  # since the last log row
        self.episodes = self.successes = 0  # training episodes of the finished segments
        self.started = time.perf_counter()
        try:
            self.resumed = self._resume()
        except BaseException:
            self.folder.close()
            raise
        if progress and self.resumed is not None:
            print(f"resuming {self.out} at frame {self.frames} of {cfg.frames}", file=sys.stderr)

    # ---- the two regimes ----------------------------------------------------------------------
    def train(self) -> ServoPolicy:
        """Run to the end of the budget; returns the published policy (also saved). The run
        folder's lock is released when this returns or raises."""
        try:
            (self._static if self.cfg.static else self._online)()
            return self.finish()
        finally:
            self.close()

    def close(self) -> None:
        """Release the run folder's lock."""
        self.folder.close()

    def _collector(self, student: bool) -> Collector:
        cfg = self.cfg
        env = ServoEnv(
            cfg.num_envs, tuple(cfg.sampling), n_obs=cfg.n_obs, observation=cfg.observation
        )
        policy = copy.deepcopy(self.learner.published()).eval() if student else None
        # a resumed run starts fresh episodes from a seed that depends on where it stopped
        return Collector(
            env,
            policy,
            horizon=cfg.horizon,
            expert_fraction=cfg.expert_fraction,
            seed=cfg.seed + self.frames,
        )

    def _online(self) -> None:
        cfg = self.cfg
        bar = self._bar(cfg.frames, "online frames")
        next_log, next_eval, next_ckpt = (
            next_boundary(self.frames, e)
            for e in (cfg.log_every, cfg.eval_every, cfg.checkpoint_every)
        )
        collector = None
        while self.frames < cfg.frames:
            if collector is None:  # a segment starts: at the run's start or at a cut
                self._seed_segment()
                collector, iteration = self._collector(student=True), 0
            batch = collector.collect(1)
            self.buffer.add(batch)
            n = len(batch["expert"])
            self.frames += n
            due = (self.frames - cfg.warmup_frames) // cfg.frames_per_update
            while self.learner.updates < min(due, cfg.total_updates):
                self.losses.append(self.learner.update(self.buffer.sample(cfg.batch_size)))
            iteration += 1
            if iteration % cfg.sync_every == 0:
                collector.load_weights(self.learner.weights())
            bar.update(n)
            last = self.frames >= cfg.frames
            if self.frames >= next_log or last:
                evaluate_now = self.frames >= next_eval or last
                self._log(bar, evaluate_now, collector)
                next_log = next_boundary(self.frames, cfg.log_every)
                if evaluate_now:
                    next_eval = next_boundary(self.frames, cfg.eval_every)
            if last or self.frames >= next_ckpt:
                self.episodes += collector.episodes
                self.successes += collector.successes
                collector = None
            if self.frames >= next_ckpt and not last:  # the final commit is finish()'s
                self._save_resume()
                next_ckpt = next_boundary(self.frames, cfg.checkpoint_every)
        bar.close()

    def _static(self) -> None:
        cfg = self.cfg
        if self.frames < cfg.frames:  # collect the dataset once, the expert driving
            bar = self._bar(cfg.frames, "static dataset frames")
            next_ckpt, collector = next_boundary(self.frames, cfg.checkpoint_every), None
            while self.frames < cfg.frames:
                if collector is None:  # a segment starts: at the run's start or at a cut
                    collector = self._collector(student=False)
                batch = collector.collect(1)
                keep = min(len(batch["expert"]), cfg.frames - self.frames)
                self.buffer.add({k: v[:keep] for k, v in batch.items()})
                self.frames += keep
                bar.update(keep)
                if next_ckpt <= self.frames < cfg.frames:
                    self._save_resume()
                    next_ckpt, collector = next_boundary(self.frames, cfg.checkpoint_every), None
            bar.close()
            self._save_resume()
        per_epoch = max(1, len(self.buffer) // cfg.batch_size)
        bar = self._bar(cfg.total_updates, f"static updates ({cfg.epochs} epochs)")
        bar.update(self.learner.updates)
        order = None
        self._seed_segment()
        while self.learner.updates < cfg.total_updates:
            i = self.learner.updates % per_epoch
            if i == 0 or order is None:  # each epoch's order comes from (seed, epoch): resumable
                epoch_rng = np.random.default_rng([cfg.seed, self.learner.updates // per_epoch])
                order = epoch_rng.permutation(len(self.buffer))
            index = order[i * cfg.batch_size : (i + 1) * cfg.batch_size]
            self.losses.append(self.learner.update(self.buffer.gather(index)))
            bar.update(1)
            if self.learner.updates % per_epoch == 0 or self.learner.updates == cfg.total_updates:
                epoch = self.learner.updates // per_epoch
                last = self.learner.updates == cfg.total_updates
                self._log(bar, last or epoch % max(1, cfg.epochs // 5) == 0, None)
                if epoch % max(1, cfg.epochs // 5) == 0 and not last:  # the last is finish()'s
                    self._save_resume()
                    self._seed_segment()
        bar.close()

    # ---- logging, evaluation, checkpoints -----------------------------------------------------
    def _bar(self, total: int, desc: str):
        return tqdm(
            total=total,
            desc=desc,
            disable=not self.progress,
            unit_scale=True,
            initial=min(self.frames, total) if "frames" in desc else 0,
        )

    def validate(self) -> dict:
        """SR of the published policy on `eval_trials` validation episodes (eval_seed) of each
        training set; with several sets the val_* figures are their means, and val_sr_<set>
        each set's SR."""
        from diffhead.bench import evaluate

        rows = []
        for set_name in self.cfg.sampling:
            report = evaluate(
                self.learner.published(),
                set_name,
                trials=self.cfg.eval_trials,
                seed=self.cfg.eval_seed,
                observation=self.cfg.observation,
                progress=False,
            )
            rows.append(
                {
                    "val_sr": report.sr,
                    "val_sr_paper": report.sr_paper,
                    "val_te_mean_all": report.te_mean_all,
                    "val_re_mean_all": report.re_mean_all,
                    "val_feature_losses": report.feature_losses,
                }
            )
        out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        out["val_feature_losses"] = int(sum(r["val_feature_losses"] for r in rows))
        if len(rows) > 1:
            sets = zip(self.cfg.sampling, rows, strict=True)
            out.update({f"val_sr_{s}": r["val_sr"] for s, r in sets})
        return out

    def _log(self, bar, evaluate_now: bool, collector) -> None:
        """Append a log row (loss averaged since the last row) and rewrite the log files."""
        elapsed = time.perf_counter() - self.started
        row = {
            "frames": self.frames,
            "updates": self.learner.updates,
            "loss": float(np.mean(self.losses)) if self.losses else None,
            "lr": self.learner.lr_at(self.learner.updates),
            "frames_per_s": self.frames / max(elapsed, 1e-9),
            "elapsed_s": elapsed,
        }
        episodes = self.episodes + (collector.episodes if collector is not None else 0)
        if episodes:
            successes = self.successes + (collector.successes if collector is not None else 0)
            row["train_episode_success"] = successes / episodes
        if evaluate_now:
            row.update(self.validate())
        self.rows.append(row)
        self.losses = []
        bar.set_postfix(
            {k: round(v, 4) for k, v in row.items() if k in ("loss", "val_sr") and v is not None}
        )
        self.folder.write_log(self.cfg.to_dict(), self.rows, self.policy.meta.get("observation"))

    def _seed_segment(self) -> None:
        """Seed torch's global generator for the segment that starts here (see the module
        docstring): a resumed run draws the same loss noise as an uninterrupted one."""
        torch.manual_seed(segment_seed(self.cfg.seed, self.frames, self.learner.updates))

    def _save_resume(self) -> None:
        """Commit a checkpoint: learner, buffer, counters, rows and the pending losses."""
        state = {
            "frames": self.frames,
            "rows": self.rows,
            "losses": self.losses,
            "episodes": self.episodes,
            "successes": self.successes,
            "elapsed_s": time.perf_counter() - self.started,
        }
        self.folder.commit(self.learner, self.cfg.to_dict(), state, self.buffer)

    def _resume(self) -> int | None:
        """Restore the last committed checkpoint; returns its frame count (None: fresh run)."""
        state = self.folder.load(self.learner, self.cfg.to_dict(), self.buffer)
        if state is None:
            return None
        self.frames, self.rows = int(state["frames"]), list(state["rows"])
        self.losses = [float(x) for x in state["losses"]]
        self.episodes, self.successes = int(state["episodes"]), int(state["successes"])
        self.started -= float(state["elapsed_s"])
        if self.buffer.added != self.frames:
            raise ValueError(
                f"{self.out / 'resume'}: the buffer holds {self.buffer.added} "
                f"frames, the learner state {self.frames}"
            )
        return self.frames

    def finish(self) -> ServoPolicy:
        """Commit the final state, then publish the policy (in that order: see runlog)."""
        self._save_resume()
        return self.folder.publish(self.learner, self.cfg.to_dict(), self.rows)


def train(cfg: TrainConfig, out: str | Path, *, progress: bool = True) -> ServoPolicy:
    """Train per `cfg` into folder `out` (resuming what is there); returns the policy."""
    return Run(cfg, out, progress=progress).train()
