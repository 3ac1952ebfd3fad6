"""The run skeleton the online, static and sequence trainers specialise.

`RunConfig` is the base of the training configs (`TrainConfig`, `SequenceConfig`): the fields
they share and their one check. `RunBase` is one run in a folder: the counters (frames, log
rows, pending losses, training episodes), validation on the training sets, log rows on fixed
frame grids, atomic checkpoints and resume through `runlog.RunFolder`, and publishing the
policy. A trainer builds its policy and learner (`_build`) and trains from the counters to the
end of the budget (`_train`), calling `_maybe_log` after each step and `_save_resume` at its
cuts; everything else is here once.

A resumed run starts where the last commit left the counters; the log, eval and checkpoint
cadences are grids of frames (`next_boundary`), so it writes the rows an uninterrupted run
writes.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import ClassVar

import numpy as np

from diffhead._checks import MAX_ENVS, check_seed, check_size
from diffhead._config import DictConfig, check_fields
from diffhead._progress import progress as progress_bar

from .buffer import ReplayBuffer
from .learn import Learner
from .runlog import RunFolder, next_boundary

__all__ = [
    "RunBase",
    "RunConfig",
    "start_from",
]

logger = logging.getLogger(__name__)


def start_from(policy, checkpoint: str):
    """Load the weights of `checkpoint` (a path or a shipped name) into `policy`, the policy a
    config describes, to fine-tune it; ValueError when the checkpoint is another network."""
    from diffhead.adapters import ServoPolicy  # the adapters import the trainers' configs

    start = ServoPolicy.load(checkpoint)
    try:
        policy.load_state_dict(start.state_dict())
    except RuntimeError as err:
        raise ValueError(
            f"init checkpoint {checkpoint!r} does not match the architecture this config "
            f"describes: {err}"
        ) from None
    return policy


class RunConfig(DictConfig):
    """Base of the frozen training-config dataclasses: the shared fields' one check.

    Every training config has these fields: `frames` (labelled frames of the whole run),
    `num_envs`, `sampling` (the training sets), `expert_fraction` (share of expert-driven
    episodes), `width`, `depth`, `steps` (sampler steps, None: the head's default), `lr`,
    `weight_decay`, `ema_decay` (None: no EMA), `log_every`, `eval_every`, `eval_trials`,
    `eval_seed` (validation, never the tables' seed 0), `checkpoint_every` (frames between
    commits) and `seed`. Each config declares them itself, with its own defaults and in the
    order its saved configs have always had (log.json, policy.json and resume checkpoints
    keep their layout); this base holds what is common to all of them.

    `check()`, the first thing each `__post_init__` does: every field against its annotation
    (`check_fields`: no bool for an int, no 5000.0 for a count, finite floats), then the ints
    >= 1 named in `POSITIVE_INTS` (sizes, counts, cadences), the numbers >= 0 in
    `NON_NEGATIVE`, the numbers > 0 in `POSITIVE`, the seeds (`MAX_SEED`) and the ranges of
    the shared fields.
    A subclass extends the three tuples with its own fields.
    """

    POSITIVE_INTS: ClassVar[tuple[str, ...]] = (
        "frames",
        "num_envs",
        "width",
        "log_every",
        "eval_every",
        "eval_trials",
        "checkpoint_every",
    )
    NON_NEGATIVE: ClassVar[tuple[str, ...]] = ("depth", "weight_decay", "eval_seed", "seed")
    POSITIVE: ClassVar[tuple[str, ...]] = ("lr",)
    NETWORK_FIELDS: ClassVar[tuple[str, ...]] = ("width", "depth", "steps")
    """The fields that describe the network rather than the run: `train(policy, config)`
    refuses them away from their defaults, as the policy defines its network."""
    MAX_SEED: ClassVar[int] = 2**32 - 1
    """`seed` and `eval_seed` are 32-bit: the seeds a run derives from them (seed + frames for
    a collector, 1000 * seed + frames + 1 for a sequence segment) stay inside numpy's and
    torch's ranges for any frame count."""
    EXECUTION_FIELDS: ClassVar[tuple[str, ...]] = ()
    """The fields that say where a run executes, not what it trains (the collector workers,
    the cluster): a run folder resumes under other values of them, the rest of the config
    must match."""

    def check(self) -> None:
        """Raise ValueError naming the first field out of its type or range."""
        check_fields(self)
        for name in self.POSITIVE_INTS:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        for name in self.NON_NEGATIVE:
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in self.POSITIVE:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("seed", "eval_seed"):
            check_seed(name, getattr(self, name), self.MAX_SEED)
        check_size("num_envs", self.num_envs, 1, MAX_ENVS)  # ServoEnv's bound, before any write
        steps = self.steps
        if steps is not None and steps < 1:
            raise ValueError(f"steps must be None or an int >= 1, got {steps}")
        fraction = self.expert_fraction
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"expert_fraction must be in [0, 1], got {fraction}")
        ema = self.ema_decay
        if ema is not None and not 0.0 <= ema < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1) or None, got {ema}")

    @property
    def total_updates(self) -> int:
        """Gradient steps of the whole run (sets the LR schedule)."""
        raise NotImplementedError


class RunBase:
    """One training run in folder `out` (locked while this object lives; resumes what is
    there). Subclasses set `_build` (policy, learner, replay buffer or None) and `_train`.

    Counters: `frames` (labelled frames so far), `rows` (the log), `losses` (update losses
    since the last row), `episodes` / `successes` (training episodes ended in the finished
    segments; a segment runs from the start or a checkpoint cut to the next), `learner.updates`.
    """

    NO_LOSS: ClassVar[float | None] = None
    """A row's loss when no update happened since the previous row (None: JSON null)."""
    ALWAYS_EPISODE_SUCCESS: ClassVar[bool] = False
    """Log `train_episode_success` before any episode has ended too (as 0.0)."""

    def __init__(
        self, cfg: RunConfig, out: str | Path, *, policy=None, progress: bool = True
    ) -> None:
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        self.given = policy  # the policy to train (`train(policy, cfg)`); None: built from cfg
        # built before the folder is made or locked: a config the builders refuse writes nothing
        self.policy, self.learner, self.buffer = self._build()
        self.folder = RunFolder(out)  # locked until train() ends or close()
        try:
            self.frames = 0
            self.rows: list[dict] = []
            self.losses: list[float] = []  # since the last log row
            self.episodes = self.successes = 0
            self.started = time.perf_counter()
            self.resumed = self._resume()
        except BaseException:
            self.folder.close()
            raise
        if progress and self.resumed is not None:
            logger.info("resuming %s at frame %d of %d", self.out, self.frames, cfg.frames)

    # ---- what a trainer specialises -----------------------------------------------------------
    def _build(self) -> tuple[object, Learner, ReplayBuffer | None]:
        """The policy, its learner and the replay buffer (None: the run keeps no buffer)."""
        raise NotImplementedError

    def _learner(self, policy, *, warmup: int, grad_clip: float = 1.0) -> Learner:
        """The AdamW + EMA learner of `policy` per the config (LR warm-up over `warmup`
        updates, then a cosine over the run's `total_updates`)."""
        cfg = self.cfg
        return Learner(
            policy,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            warmup=warmup,
            total_updates=cfg.total_updates,
            grad_clip=grad_clip,
            ema_decay=cfg.ema_decay,
        )

    def _train(self) -> None:
        """Train from the counters to the end of the budget (the final commit is finish()'s)."""
        raise NotImplementedError

    def validate(self) -> dict:
        """The validation fields of a log row."""
        raise NotImplementedError

    def _interval_fields(self) -> dict:
        """A trainer's own fields of a log row, about the interval since the previous row
        (none by default)."""
        return {}

    segment = None
    """The running segment's episode counter (a `Collector` or a `Rollout`), None between
    segments: its `episodes` / `successes` join the run's at `_end_segment`."""

    def _episode_counts(self) -> tuple[int, int]:
        """(episodes, successes) of training so far, the running segment's included."""
        if self.segment is None:
            return self.episodes, self.successes
        return self.episodes + self.segment.episodes, self.successes + self.segment.successes

    def _end_segment(self) -> None:
        self.episodes, self.successes = self._episode_counts()
        self.segment = None

    # ---- the run ------------------------------------------------------------------------------
    def train(self):
        """Run to the end of the budget; returns the published policy (also saved). The run
        folder's lock is released when this returns or raises."""
        try:
            self._train()
            return self.finish()
        finally:
            self.close()

    def close(self) -> None:
        """Release the run folder's lock."""
        self.folder.close()

    def finish(self):
        """Commit the final state, then publish the policy (in that order: see runlog)."""
        self._save_resume()
        return self.folder.publish(self.learner, self.cfg.to_dict(), self.rows)

    # ---- cadences, validation, log ------------------------------------------------------------
    def _bar(self, total: int, desc: str, initial: int = 0):
        return progress_bar(total, desc, enabled=self.progress, unit_scale=True, initial=initial)

    def _start_cadences(self) -> None:
        """The next log, eval and checkpoint boundaries after the current frame count."""
        cfg = self.cfg
        self._next_log, self._next_eval, self._next_checkpoint = (
            next_boundary(self.frames, every)
            for every in (cfg.log_every, cfg.eval_every, cfg.checkpoint_every)
        )

    def _maybe_log(self, bar, last: bool) -> None:
        """Log a row when the frame count has passed a log boundary or the run ends; the row
        is validated too at an eval boundary and at the end."""
        if self.frames >= self._next_log or last:
            evaluate_now = self.frames >= self._next_eval or last
            self._log(bar, evaluate_now)
            self._next_log = next_boundary(self.frames, self.cfg.log_every)
            if evaluate_now:
                self._next_eval = next_boundary(self.frames, self.cfg.eval_every)

    @property
    def _checkpoint_due(self) -> bool:
        return self.frames >= self._next_checkpoint

    def _cut(self) -> None:
        """Commit a checkpoint at a checkpoint boundary and move that boundary on (the log
        and eval boundaries stay where they are)."""
        self._save_resume()
        self._next_checkpoint = next_boundary(self.frames, self.cfg.checkpoint_every)

    def _evaluate_sets(self, observation: str = "exact") -> dict:
        """{set: Report} of the published policy on `eval_trials` episodes of `eval_seed`, for
        every training set, the student seeing `observation`."""
        from diffhead.bench import evaluate

        return {
            s: evaluate(
                self.learner.published(),
                s,
                trials=self.cfg.eval_trials,
                seed=self.cfg.eval_seed,
                observation=observation,
                progress=False,
            )
            for s in self.cfg.sampling
        }

    def _log(self, bar, evaluate_now: bool) -> dict:
        """Append a log row (loss averaged since the last row); the log files get it with the
        next commit."""
        elapsed = time.perf_counter() - self.started
        row = {
            "frames": self.frames,
            "updates": self.learner.updates,
            "loss": float(np.mean(self.losses)) if self.losses else self.NO_LOSS,
            "lr": self.learner.lr_at(self.learner.updates),
            "frames_per_s": self.frames / max(elapsed, 1e-9),
            "elapsed_s": elapsed,
        }
        episodes, successes = self._episode_counts()
        if episodes or self.ALWAYS_EPISODE_SUCCESS:
            row["train_episode_success"] = successes / max(episodes, 1)
        row.update(self._interval_fields())
        if evaluate_now:
            row.update(self.validate())
        self.rows.append(row)
        self.losses = []
        shown = ("loss", "val_sr")
        bar.set_postfix(
            {
                k: round(v, 4)
                for k, v in row.items()
                if (k in shown or k.startswith("val_sr_")) and v is not None
            }
        )
        return row  # written to log.json / log.csv with the next commit (`_save_resume`)

    def _write_log(self) -> None:
        """Rewrite the log files from the rows so far: call right after a commit or a resume,
        when they are the committed rows (runlog: the log is never ahead of the checkpoint)."""
        self.folder.write_log(self.cfg.to_dict(), self.rows, self.policy.meta.get("observation"))

    # ---- checkpoints --------------------------------------------------------------------------
    def _save_resume(self) -> None:
        """Commit a checkpoint: learner, buffer, counters, rows and the pending losses."""
        state = {
            "frames": self.frames,
            "rows": self.rows,
            "losses": self.losses,
            "episodes": self.episodes,
            "successes": self.successes,
            "elapsed_s": time.perf_counter() - self.started,
            "policy": self._policy_record(),
        }
        self.folder.commit(self.learner, self.cfg.to_dict(), state, self.buffer)
        self._write_log()

    def _policy_record(self) -> dict:
        """The trained policy's config without its free `meta`, as the resume state keeps it:
        a rerun with another policy (another network, input mapping or head) is refused."""
        return {k: v for k, v in self.policy.config().items() if k != "meta"}

    def _check_policy(self, state: dict) -> None:
        """Refuse a resume state of another policy (a state saved before 0.3 has no record)."""
        saved = state.get("policy")
        if saved is not None and saved != self._policy_record():
            raise ValueError(
                f"{self.out / 'resume'} was trained with another policy ({saved}); this run's "
                f"is {self._policy_record()}: use a new out folder"
            )

    def _comparable(self, saved: dict) -> dict:
        """A saved config as this run's compares with it: today's form (fields added since,
        with the values the saved run had), its `EXECUTION_FIELDS` taken from this run."""
        here = {k: getattr(self.cfg, k) for k in self.cfg.EXECUTION_FIELDS}
        return type(self.cfg).from_dict(saved).replace(**here).to_dict()

    def _resume(self) -> int | None:
        """Restore the last committed checkpoint; returns its frame count (None: fresh run)."""
        state = self.folder.load(
            self.learner,
            self.cfg.to_dict(),
            self.buffer,
            normalize=self._comparable,
            check=self._check_policy,
        )
        if state is None:
            return None
        self.frames, self.rows = int(state["frames"]), list(state["rows"])
        self.losses = [float(x) for x in state["losses"]]
        self.episodes, self.successes = int(state["episodes"]), int(state["successes"])
        self.started -= float(state["elapsed_s"])
        if self.buffer is not None and self.buffer.added != self.frames:
            raise ValueError(
                f"{self.out / 'resume'}: the buffer holds {self.buffer.added} "
                f"frames, the learner state {self.frames}"
            )
        self._write_log()  # a log ahead of the checkpoint (an older diffhead's) is cut back
        return self.frames
