"""`OnnxPolicy`: a policy exported by `ServoPolicy.export_onnx`, run by onnxruntime, without
torch.

This module and everything it imports (`diffhead.obs`, `diffhead.control`, numpy, and
onnxruntime / OpenCV when used) work on a machine without torch: a robot that runs an
exported policy needs the `deploy` extra (onnxruntime) and, for a PnP-pose or residual policy,
OpenCV (`sim`), nothing else. Exporting (`diffhead.adapters.deploy.export_onnx`) needs torch.

The graph of a file (see `diffhead.adapters.deploy`) takes the initial noise as an input, so
the noise source is the one choice left to the runtime (`OnnxPolicy(noise=)`):

* "numpy" (default, no torch needed): `numpy.random.default_rng(seed).standard_normal` with
  the file's seed, re-seeded by `reset()`; reproducible run to run, the same N(0, I)
  distribution as the torch policy's noise, but not the same numbers, so its twists are the
  torch policy's law with other draws (equal success rates within sampling error, not equal
  twists; a deterministic decoder, e.g. regression, has no noise and gives equal twists).
* "torch": the torch policy's own stream (a `torch.Generator` seeded with the file's seed,
  draws in the same order), so `reset` / `act` give the torch policy's twists to float
  rounding. Needs torch.

Where this module sits: at the adapters' floor (it runs the world's PnP and laws as a
`ServoPolicy` does), outside the `diffhead.adapters` package only so that its import chain
avoids torch; `diffhead.adapters.OnnxPolicy` and `diffhead.adapters.deploy.OnnxPolicy` are the
same class. The receding-horizon `ActionQueue` lives here too, shared with `ServoPolicy`.
"""

from __future__ import annotations

import importlib
import json
import os
from collections.abc import Callable

import numpy as np

from diffhead._extras import require
from diffhead.control.pnp import PoseEstimator
from diffhead.control.policies import IMAGE_ONLY, make_controller
from diffhead.obs import ServoObs

__all__ = [
    "FORMAT",
    "NOISE_SOURCES",
    "ActionQueue",
    "OnnxPolicy",
    "graph_feed",
    "missing_fields",
    "register_fingerprint",
    "residual_base",
]

FORMAT = "diffhead.onnx/1"
"""The export format an `OnnxPolicy` reads (`diffhead.format` in the file's metadata)."""

NOISE_SOURCES = ("numpy", "torch")
"""`OnnxPolicy(noise=)` choices (see the module): numpy's seeded generator (the default, no
torch) or the torch policy's seeded `torch.Generator` (its twists exactly; needs torch)."""


class ActionQueue:
    """The receding-horizon queue of a batch of B envs (numpy, shared by the torch and ONNX
    policies): `twists` (B, n_act, 6) planned twists, `next` (B,) the index of the next one.

    An env is due for a plan when it can act and has used up its queue; an env that cannot act
    gets a zero twist and is due again as soon as it can.
    """

    def __init__(self, n_act: int) -> None:
        self.n_act = n_act
        self.twists: np.ndarray | None = None
        self.next: np.ndarray | None = None

    def clear(self) -> None:
        self.twists = self.next = None

    def start(self, batch: int) -> bool:
        """Make room for `batch` envs; True when the queue was allocated (the first act()
        after `clear`).

        Raises ValueError when the queue holds plans for another number of envs: silently
        reallocating would drop every env's plan (and a policy's recurrent state) mid-episode,
        so a new batch size needs an explicit `reset()` (which clears the queue) first.
        """
        if self.next is None:
            self.twists = np.zeros((batch, self.n_act, 6))
            self.next = np.full(batch, self.n_act)
            return True
        if self.next.shape[0] != batch:
            raise ValueError(
                f"act() got a batch of {batch} envs, but the running episodes are "
                f"{self.next.shape[0]} envs; call reset() first to start episodes with "
                "another batch size"
            )
        return False

    def expire(self, mask: np.ndarray) -> None:
        """Drop the plans of the envs in `mask` (B,) bool (they replan at their next step)."""
        if mask.shape != self.next.shape or mask.dtype != bool:
            raise ValueError(
                f"mask must be a ({self.next.shape[0]},) bool array, got {mask.shape} {mask.dtype}"
            )
        self.next[mask] = self.n_act

    def due(self, ok: np.ndarray) -> np.ndarray:
        """(B,) bool: the envs that can act (`ok`) and need a new plan."""
        return ok & (self.next >= self.n_act)

    def fill(self, due: np.ndarray, chunk: np.ndarray) -> None:
        """Queue the first n_act twists of `chunk` (n_due, >= n_act, 6) for the due envs."""
        self.twists[due] = chunk[:, : self.n_act]
        self.next[due] = 0

    def pop(self, ok: np.ndarray) -> np.ndarray:
        """Twists (B, 6) float64: the next queued one where `ok`, zero elsewhere."""
        twist = np.zeros((ok.shape[0], 6))
        rows = np.flatnonzero(ok)
        twist[rows] = self.twists[rows, self.next[rows]]
        self.next[rows] += 1
        self.next[~ok] = self.n_act  # replan once the points are seen again
        return twist


def residual_base(name: object, board: dict | None):
    """The image-only controller a residual policy adds (`control.make_controller`)."""
    if name not in IMAGE_ONLY:
        raise ValueError(
            f"residual must be None or one of {', '.join(IMAGE_ONLY)} (a law that reads only "
            f"the corners), got {name!r}"
        )
    return make_controller(name, board)


def missing_fields(reader: str, missing) -> ValueError:
    """The error for a policy whose network (`reader`, its name) reads observation fields
    `missing` that the observation lacks (None): one text for the eager, compiled and ONNX
    paths."""
    return ValueError(
        f"{reader} reads {', '.join(missing)}, which this observation does not have "
        "(privileged fields are None for observations from images)"
    )


def graph_feed(
    obs: ServoObs, rows: np.ndarray, inputs, dtype, reader: str = "this policy"
) -> list[np.ndarray]:
    """The arrays an act graph reads for the envs `rows` (k,) of a ServoObs: each named field's
    rows, contiguous, in numpy `dtype` (the compiled and the ONNX act() feed these; the noise
    comes after them); `valid` stays bool. A field the observation lacks raises
    `missing_fields(reader, ...)` (ValueError) before anything is fed."""
    missing = [k for k in inputs if getattr(obs, k, None) is None]
    if missing:
        raise missing_fields(reader, missing)
    return [
        np.ascontiguousarray(np.asarray(getattr(obs, k))[rows], bool if k == "valid" else dtype)
        for k in inputs
    ]


_FINGERPRINT: list[Callable[[object], dict[str, str]]] = []
"""How `OnnxPolicy(expect=)` reads a policy's export fingerprint (config, sampling plan, draws
per plan and weights hash, as export writes them): registered by `diffhead.adapters.deploy`,
which every `ServoPolicy` imports, so it is there whenever a policy to compare exists."""


def register_fingerprint(fn: Callable[[object], dict[str, str]]) -> None:
    """Set the function `OnnxPolicy(expect=policy)` compares a file's metadata with (the
    torch side, `diffhead.adapters.deploy`, registers it: this module never imports torch)."""
    _FINGERPRINT[:] = [fn]


class _NumpyNoise:
    """N(0, I) from numpy's default generator (PCG64) seeded with `seed`."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def draw(self, n: int, dim: int, dtype: np.dtype) -> np.ndarray:
        if dtype in (np.float32, np.float64):
            return self.rng.standard_normal((n, dim), dtype=dtype)
        return self.rng.standard_normal((n, dim), dtype=np.float32).astype(dtype)


class _TorchNoise:
    """The torch policy's noise: `torch.randn` from a `torch.Generator` seeded with `seed`."""

    def __init__(self, seed: int) -> None:
        try:
            self.torch = importlib.import_module("torch")
        except ImportError as err:
            raise ImportError(
                "OnnxPolicy(noise='torch') draws the torch policy's noise and needs torch; "
                "without torch use noise='numpy'"
            ) from err
        self.seed = seed
        self.generator = self.torch.Generator().manual_seed(seed)

    def reset(self) -> None:
        self.generator.manual_seed(self.seed)

    def draw(self, n: int, dim: int, dtype: np.dtype) -> np.ndarray:
        torch_dtype = getattr(self.torch, np.dtype(dtype).name)
        return self.torch.randn(n, dim, generator=self.generator, dtype=torch_dtype).numpy()


def _pose_points(encoder: dict, n_points: int) -> np.ndarray | None:
    """The PnP points of a corner encoder's config (None: the true pose or no pose)."""
    points = encoder.get("pose_points") if isinstance(encoder, dict) else None
    if points is None:
        return None
    try:
        points = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        points = np.zeros(0)
    if points.shape != (n_points, 3) or not np.all(np.isfinite(points)):
        raise ValueError(
            f"the file's encoder pose_points must be {n_points} finite 3D points (metres), got "
            f"shape {points.shape}"
        )
    return points


class OnnxPolicy:
    """An exported policy run by onnxruntime: `reset(mask)`, `act(obs) -> twist (B, 6)`.

    Args:
        path: a file written by `ServoPolicy.export_onnx`.
        expect: a ServoPolicy the file must have been exported from (same config, sampling
            plan and weights); ValueError naming what differs otherwise.
        threads: onnxruntime intra-op threads (1: one core, the latency setting).
        noise: where the initial noise of each plan comes from, one of `NOISE_SOURCES`:
            "numpy" (default; no torch) or "torch" (the torch policy's draws: its twists
            exactly). See the module.

    Its `board` is the exported policy's board config, which a `VisibilityFilter` in front
    of it reads, as it reads a `ServoPolicy`'s. A PnP-pose policy's pose (`CornerEncoder(
    pose_points=)`) is estimated here with OpenCV, and a residual policy's law (`ServoPolicy(
    residual=...)`, recorded in the file) runs here in numpy, added to the graph's twist as
    `ServoPolicy.act` adds it; its safety filter (`ServoPolicy.safety`, recorded in the file's
    deployment settings) runs last, as in `ServoPolicy.act`, and its corner filter
    (`ServoPolicy.corner_filter`, recorded there too) first. The draws averaged per plan are
    in the graph. `dtype` is the graph's numpy float type.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        expect: object | None = None,
        threads: int = 1,
        *,
        noise: str = "numpy",
    ) -> None:
        if noise not in NOISE_SOURCES:
            raise ValueError(f"unknown noise source {noise!r}; valid: {', '.join(NOISE_SOURCES)}")
        ort = require("onnxruntime")
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = int(threads)
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("diffhead.format") != FORMAT:
            raise ValueError(
                f"{path} is not a {FORMAT} policy export (format "
                f"{meta.get('diffhead.format')!r}); export it again with "
                "ServoPolicy.export_onnx"
            )
        self.meta = meta
        if expect is not None:
            self._check_matches(expect, path)
        self.inputs = json.loads(meta["diffhead.inputs"])
        self.noise_dim, self.n_act = int(meta["diffhead.noise_dim"]), int(meta["diffhead.n_act"])
        self.n_obs, self.n_points = int(meta["diffhead.n_obs"]), int(meta["diffhead.n_points"])
        self.seed = int(meta["diffhead.seed"])
        self.dtype = np.dtype(meta["diffhead.dtype"])
        config = json.loads(meta["diffhead.policy"])
        encoder = config.get("encoder") or {}
        self.reader = str(encoder.get("class") or encoder.get("type") or "this policy")
        self.board = config["board"]  # the exported policy's board config (None: one 0.2 m tag)
        points = _pose_points(config.get("encoder"), self.n_points)
        self._estimate_pose = (lambda obs: obs) if points is None else PoseEstimator(points)
        settings = (config.get("deploy") or {}).get("corner_filter")  # `ServoPolicy`'s
        if settings is None:
            self.corner_filter = None
        else:
            from diffhead.control.filtered import CornerFilter

            self.corner_filter = CornerFilter(self.board, **settings)
        self.can_act = meta.get("diffhead.can_act", "all")  # the encoder's rule (from_net's)
        residual = config.get("residual")
        self.residual_base = None if residual is None else residual_base(residual, self.board)
        safety = (config.get("deploy") or {}).get("safety")  # the policy's safety filter
        if safety is not None:
            from diffhead.control import VisibilityFilter

            safety = VisibilityFilter(None, board=self.board)
        self.safety = safety
        self.noise = noise
        self._noise = _NumpyNoise(self.seed) if noise == "numpy" else _TorchNoise(self.seed)
        self._queue = ActionQueue(self.n_act)

    def _check_matches(self, policy: object, path) -> None:
        if not _FINGERPRINT:  # no ServoPolicy was ever imported: `policy` is not one
            raise TypeError(f"expect must be a ServoPolicy, got {type(policy).__name__}")
        want = _FINGERPRINT[0](policy)
        meta = {"diffhead.samples": "1", **self.meta}  # exported before `samples` existed: 1
        differ = [k.removeprefix("diffhead.") for k, v in want.items() if meta.get(k) != v]
        if differ:
            raise ValueError(
                f"{path} was exported from another policy (mismatch in: "
                f"{', '.join(differ)}); export this policy again"
            )

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start new episodes: all (mask None, the noise generator reseeded) or mask[i] True.

        As `ServoPolicy.reset`: only `reset()` lets the next act() bring another batch size.
        """
        if self.corner_filter is not None:
            self.corner_filter.reset(None if mask is None else np.asarray(mask))
        if mask is None or self._queue.next is None:
            self._queue.clear()
            if mask is None:
                self._noise.reset()
            return
        self._queue.expire(np.asarray(mask))

    def act(self, obs: ServoObs) -> np.ndarray:
        """Twists (B, 6) float64 in the camera frame (m/s, rad/s), as `ServoPolicy.act`
        (ValueError for a batch size other than the running episodes': `reset()` first)."""
        if not isinstance(obs, ServoObs):
            raise TypeError(f"act() needs a ServoObs, got {type(obs).__name__}")
        obs.validate()
        if (obs.n_obs, obs.n_points) != (self.n_obs, self.n_points):
            raise ValueError(
                f"this policy reads n_obs={self.n_obs} frames of {self.n_points} "
                f"points, got {obs.n_obs} of {obs.n_points}"
            )
        if self.corner_filter is not None:
            obs = self.corner_filter(obs)
        obs = self._estimate_pose(obs)
        self._queue.start(obs.batch_size)
        valid = np.asarray(obs.valid, dtype=bool)
        ok = valid.any(axis=-1) if self.can_act == "any" else valid.all(axis=-1)
        need = self._queue.due(ok)
        if need.any():
            rows = np.flatnonzero(need)
            arrays = graph_feed(obs, rows, self.inputs, self.dtype, self.reader)
            feed = dict(zip(self.inputs, arrays, strict=True))
            if self.noise_dim:  # a deterministic decoder's graph has no noise input
                feed["noise"] = self._noise.draw(len(rows), self.noise_dim, self.dtype)
            chunk = self.session.run(None, feed)[0]
            self._queue.fill(need, chunk.astype(np.float64))
        twist = self._queue.pop(ok)
        if self.residual_base is not None:
            twist = twist + self.residual_base.act(obs)
        if self.safety is not None:
            twist = self.safety.filter(twist, obs)
        self.executed(twist)  # what act() returns is what runs unless the caller says otherwise
        return twist

    def executed(self, twist: np.ndarray) -> None:
        """As `ServoPolicy.executed`: the twists (B, 6) the robot ran this step, for the
        corner filter's prediction (nothing to do without one)."""
        if self.corner_filter is not None:
            self.corner_filter.commanded(twist)

    def __repr__(self) -> str:
        return f"OnnxPolicy(n_act={self.n_act}, noise={self.noise!r})"
