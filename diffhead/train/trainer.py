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

With `workers` >= 1 the envs run in collector actors (`distributed`, Ray) while this process
learns: the counters, the update-to-data ratio, the checkpoints and resume from the last
commit work as above, but which frames arrive when depends on timing, so such a run is not
reproduced bit for bit (docs/distributed.md). Its log rows add `collector_restarts` and
`learner_wait` (the share of the interval the learner waited for frames).
"""

from __future__ import annotations

import copy
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from diffhead.adapters import DECODERS, ENCODERS, ServoPolicy
from diffhead.sim import ServoEnv
from diffhead.sim.observation import describe_observation

from .base import RunBase, RunConfig, start_from
from .buffer import ReplayBuffer
from .collect import Collector, transition_specs
from .config import TrainConfig
from .distributed import CollectorPool, ray_session
from .learn import Learner
from .runlog import segment_seed

__all__ = [
    "Run",
    "build_policy",
    "train",
]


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
        residual=cfg.residual,
    )
    policy.corner_filter = cfg.corner_filter
    return policy if cfg.init is None else start_from(policy, cfg.init)


class Run(RunBase):
    """One training run in a folder: online or static per `cfg.static` (see the module
    docstring; the counters, log, checkpoints and resume are `RunBase`'s). The policy is the
    one given (`train(policy, cfg)`, cfg as `policy_config` made it) or `build_policy(cfg)`."""

    def _build(self) -> tuple[ServoPolicy, Learner, ReplayBuffer]:
        cfg = self.cfg
        policy = build_policy(cfg) if self.given is None else self.given
        learner = self._learner(policy, warmup=cfg.lr_warmup)
        dtype = str(policy._dtype()).removeprefix("torch.")  # the buffer stores the policy's
        specs = transition_specs(cfg.n_obs, POINTS, cfg.horizon, dtype)
        capacity = cfg.frames if cfg.static else min(cfg.buffer_capacity, cfg.frames)
        return policy, learner, ReplayBuffer(capacity, specs, seed=cfg.seed)

    def _train(self) -> None:
        (self._static if self.cfg.static else self._online)()

    def _env_args(self) -> dict:
        """The keyword arguments of a collector's `ServoEnv`."""
        cfg = self.cfg
        return {
            "num_envs": cfg.num_envs,
            "sampling": tuple(cfg.sampling),
            "n_obs": cfg.n_obs,
            "observation": cfg.observation,
            "hard_turns": cfg.hard_turns,
        }

    def _collector_args(self, seed: int) -> dict:
        """The keyword arguments of a `Collector` but its env and policy."""
        cfg = self.cfg
        return {
            "horizon": cfg.horizon,
            "expert_fraction": cfg.expert_fraction,
            "seed": seed,
            "observed_teacher_radius": cfg.observed_teacher_radius,
        }

    def _collector(self, student: bool) -> Collector:
        policy = copy.deepcopy(self.learner.published()).eval() if student else None
        # a resumed run starts fresh episodes from a seed that depends on where it stopped
        seed = self.cfg.seed + self.frames
        return Collector(ServoEnv(**self._env_args()), policy, **self._collector_args(seed))

    def _online(self) -> None:
        if self.cfg.workers:
            self._online_workers()
            return
        cfg = self.cfg
        bar = self._bar(cfg.frames, "online frames", initial=min(self.frames, cfg.frames))
        self._start_cadences()
        while self.frames < cfg.frames:
            if self.segment is None:  # a segment starts: at the run's start or at a cut
                self._seed_segment()
                collector, iteration = self._collector(student=True), 0
                self.segment = collector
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
            self._maybe_log(bar, last)
            if last or self._checkpoint_due:
                self._end_segment()
            if self._checkpoint_due and not last:  # the final commit is finish()'s
                self._cut()
        bar.close()

    pool: CollectorPool | None = None
    """The collector actors of a run with workers, while it collects."""

    MIN_CALL_FRAMES = 64
    """A collector actor's call collects at least this many frames (whole control steps of its
    `num_envs` envs): the per-call cost of Ray (a few ms) stays small beside the collecting."""

    def _spawn(self, worker: int, incarnation: int) -> tuple:
        """The `CollectorWorker` arguments of collector `worker`'s `incarnation`-th actor: the
        published policy as it is now (by value), its env, and a seed of (seed, frames, worker,
        incarnation), so no two actors, and no actor of a resumed run, replay the same
        episodes."""
        seed = np.random.SeedSequence([self.cfg.seed, self.frames, worker, incarnation])
        seed = int(seed.generate_state(1)[0])
        return self.learner.published(), self._env_args(), self._collector_args(seed)

    def _online_workers(self) -> None:
        """The online loop with `cfg.workers` collector actors (module `distributed`): take
        the oldest ready batch, add it to the buffer (where its frames are counted), take the
        due updates, and every `sync_every` updates hand the learner's weights to the
        collectors. Commits cut nothing: the actors collect on, and a batch in flight at a
        commit is counted after it."""
        cfg = self.cfg
        bar = self._bar(cfg.frames, "online frames", initial=min(self.frames, cfg.frames))
        self._start_cadences()
        self._seed_segment()
        steps = -(-self.MIN_CALL_FRAMES // cfg.num_envs)
        with ray_session(cfg.address, cfg.workers) as ray:
            self.pool = CollectorPool(ray, self._spawn, cfg.workers, steps)
            try:
                self._mark = (time.perf_counter(), 0, 0.0)  # the last row's time, restarts, wait
                synced = self.learner.updates
                while self.frames < cfg.frames:
                    n = self._take(self.pool.next())
                    if self.learner.updates - synced >= cfg.sync_every:
                        self.pool.sync(self.learner.weights())
                        synced = self.learner.updates
                    bar.update(n)
                    last = self.frames >= cfg.frames
                    self._maybe_log(bar, last)
                    if self._checkpoint_due and not last:  # the final commit is finish()'s
                        self._cut()
            finally:
                self.pool.close()
                self.pool = None
        bar.close()

    def _take(self, got: dict) -> int:
        """Add a collector's batch to the buffer (its frames beyond the budget dropped), count
        its frames and episodes, take the updates now due; returns the frames added."""
        cfg = self.cfg
        frames = got["frames"]
        n = min(len(frames["expert"]), cfg.frames - self.frames)
        self.buffer.add({k: v[:n] for k, v in frames.items()})
        self.frames += n
        self.episodes += got["episodes"]
        self.successes += got["successes"]
        due = (self.frames - cfg.warmup_frames) // cfg.frames_per_update
        while self.learner.updates < min(due, cfg.total_updates):
            self.losses.append(self.learner.update(self.buffer.sample(cfg.batch_size)))
        return n

    def _interval_fields(self) -> dict:
        """With workers: the collectors restarted and the share of the wall time the learner
        waited for frames, since the previous row."""
        if self.pool is None:
            return {}
        now, restarts, wait = time.perf_counter(), self.pool.restarts, self.pool.wait_s
        then, restarts_then, wait_then = self._mark
        self._mark = (now, restarts, wait)
        return {
            "collector_restarts": restarts - restarts_then,
            "learner_wait": (wait - wait_then) / max(now - then, 1e-9),
        }

    def _static(self) -> None:
        cfg = self.cfg
        if self.frames < cfg.frames:  # collect the dataset once, the expert driving
            bar = self._bar(cfg.frames, "static dataset frames", initial=self.frames)
            self._start_cadences()
            collector = None
            while self.frames < cfg.frames:
                if collector is None:  # a segment starts: at the run's start or at a cut
                    collector = self._collector(student=False)
                batch = collector.collect(1)
                keep = min(len(batch["expert"]), cfg.frames - self.frames)
                self.buffer.add({k: v[:keep] for k, v in batch.items()})
                self.frames += keep
                bar.update(keep)
                if self._checkpoint_due and self.frames < cfg.frames:
                    self._cut()
                    collector = None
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
                self._log(bar, last or epoch % max(1, cfg.epochs // 5) == 0)
                if epoch % max(1, cfg.epochs // 5) == 0 and not last:  # the last is finish()'s
                    self._save_resume()
                    self._seed_segment()
        bar.close()

    def validate(self) -> dict:
        """SR of the published policy on `eval_trials` validation episodes (eval_seed) of each
        training set; with several sets the val_* figures are their means, and val_sr_<set>
        each set's SR."""
        reports = self._evaluate_sets(self.cfg.observation)
        rows = [
            {
                "val_sr": report.sr,
                "val_sr_paper": report.sr_paper,
                "val_te_mean_all": report.te_mean_all,
                "val_re_mean_all": report.re_mean_all,
                "val_feature_losses": report.feature_losses,
            }
            for report in reports.values()
        ]
        out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        out["val_feature_losses"] = int(sum(r["val_feature_losses"] for r in rows))
        if len(rows) > 1:
            out.update({f"val_sr_{s}": r["val_sr"] for s, r in zip(reports, rows, strict=True)})
        return out

    def _seed_segment(self) -> None:
        """Seed torch's global generator for the segment that starts here (see the module
        docstring): a resumed run draws the same loss noise as an uninterrupted one."""
        torch.manual_seed(segment_seed(self.cfg.seed, self.frames, self.learner.updates))


def train(
    policy: ServoPolicy | RunConfig,
    config: RunConfig | str | Path | None = None,
    out: str | Path | None = None,
    *,
    progress: bool = True,
) -> ServoPolicy:
    """Train `policy` per `config` into the run folder `out`; returns it trained.

    The one training entry: `train(policy, TrainConfig(...), out="runs/mine")` runs the online
    trainer (paper Algorithm 1: the policy acts in `num_envs` worlds under `config.observation`,
    every visited state is labelled by the expert, a replay buffer feeds the updates; or the
    static baseline with `static=True`), and `train(policy, SequenceConfig(...), out=...)` the
    on-policy sequence trainer of recurrent nets (GraphVS). Any `ServoPolicy` trains: a
    built-in one or a user's network (`ServoPolicy.from_net`). The run folder is the trainers'
    (`runlog.RunFolder`): the config and log rows, atomic checkpoints, and a rerun of the same
    call resumes where a killed run stopped (the policy's config is compared too). What is
    published (`out/policy`, the EMA weights) is returned, and `policy` itself holds the live
    (non-EMA) weights afterwards.

    A policy defines its network, so the config's fields that describe one (`TrainConfig`:
    backbone, head, objective, width, depth, ...: `NETWORK_FIELDS`) must keep their defaults
    (ValueError naming them), unless the policy was built from this very config
    (`build_policy(config)`); horizon, n_obs and n_act are taken from the policy and logged.

    `train(config, out)` or `train(config, out=out)` (a config alone) trains the policy the
    config describes: `train(build_policy(config), config, out=out)`.
    """
    from .sequence import SequenceConfig, SequenceRun, build_graph_policy

    if isinstance(policy, RunConfig):  # train(config, out) or train(config, out=...)
        if config is not None and out is not None:
            raise TypeError(
                "train(config, out) takes the run folder once, second or as out=; got both"
            )
        policy, config, out = None, policy, (out if config is None else config)
    if not isinstance(config, RunConfig):
        raise TypeError(f"config must be a TrainConfig or SequenceConfig, got {type(config)}")
    out = check_out(out)
    sequence = isinstance(config, SequenceConfig)
    if policy is not None:
        config = policy_config(policy, config)
    elif not sequence:
        policy = build_policy(config)
    else:
        policy = build_graph_policy(config)
    run = (SequenceRun if sequence else Run)(config, out, policy=policy, progress=progress)
    return run.train()


POINTS = 4
"""Target points per frame in the online trainer's world (one tag's 4 corners)."""


def check_out(out: object) -> Path:
    """The run folder `out` as a Path: refused when missing or empty (an empty string would
    train into, and sweep, the current folder)."""
    if out is None or (isinstance(out, str) and not out.strip()):
        raise ValueError(f"out must name the run folder, got {out!r}")
    if not isinstance(out, (str, Path)):
        raise TypeError(f"out must be a str or Path, got {type(out).__name__}")
    return Path(out)


def policy_config(policy: ServoPolicy, cfg: RunConfig) -> RunConfig:
    """`cfg` for training the given `policy`: its network fields checked, horizon, n_obs, n_act
    residual and corner filter taken from the policy (TrainConfig), its observation recorded in
    the policy."""
    if not isinstance(policy, ServoPolicy):
        raise TypeError(
            f"train() trains a ServoPolicy (ServoPolicy.from_net(net) makes one of a network), "
            f"got {type(policy).__name__}"
        )
    built_from = (policy.meta.get("train") or {}) if isinstance(policy.meta, dict) else {}
    given = cfg.to_dict()
    defaults = type(cfg)().to_dict()
    described = [
        f
        for f in type(cfg).NETWORK_FIELDS
        if given[f] != defaults[f] and built_from.get(f, defaults[f]) != given[f]
    ]
    if described:
        raise ValueError(
            f"the policy defines the network; these {type(cfg).__name__} fields describe "
            f"another one: {', '.join(f'{f}={given[f]!r}' for f in described)} (leave them at "
            "their defaults, or train(config, out) to build the network the config describes)"
        )
    if isinstance(cfg, TrainConfig):
        n = policy.encoder.n_points
        if n not in (None, POINTS):
            raise ValueError(
                f"the online trainer's world shows {POINTS} corners per frame; this policy "
                f"reads {n} (n_points)"
            )
        # the policy's own residual law goes into the config: TrainConfig refuses it for a
        # static run (whose labels are the expert's full chunk) and the run records it
        cfg = replace(
            cfg,
            horizon=policy.horizon,
            n_obs=policy.n_obs,
            n_act=policy.n_act,
            residual=policy.residual,
            corner_filter=policy.corner_filter,
        )
    policy.meta = {**policy.meta, "observation": describe_observation(cfg.observation)}
    return cfg
