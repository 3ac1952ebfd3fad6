"""Observation models: how a servo world turns true camera poses into the corners a policy sees.

A model is chosen by name wherever a `ServoEnv` is made (`ServoEnv(observation=...)`,
`evaluate`, training configs, the CLI's `--observation`):

* `exact`: the analytic projection of the board corners (no error).
* `gaussian:<px>[:<goal_px>]`: the projection plus i.i.d. Gaussian pixel noise of std `<px>`
  on every corner of every frame, and of std `<goal_px>` (default `<px>`) on the goal frame.
  A goal error is a wrong target that no controller can remove (it bounds the final pose
  error); `gaussian:<px>:0` is a goal view averaged over many frames.
* `rendered[:<refine>[:<supersample>]]`: every frame rendered by PyBullet and detected by
  OpenCV (`TagDetector`); refine defaults to `DEFAULT_REFINE`, supersample to 1.
* `detector[:<path>]`: a fast model of the rendered detector's error, calibrated from real
  render + detect runs (`diffhead calibrate-detector`) and shipped as JSON
  (`diffhead/assets/detector_model.json`); `<path>` names a refitted model file.
* `rendered:camera[:<key>=<value>...]`: every frame taken by a real-like camera
  (`diffhead.sim.camera_model.CameraModel`: sensor noise, motion blur, lens distortion, an
  estimated calibration, exposure changes, latency) and detected; keys override its defaults.
* `detector:camera[:file=<path>][:<key>=<value>...]`: a fast model of `rendered:camera`'s
  corners, per-frame jitter and blur included (`diffhead.sim.camera_detector`), calibrated by
  `diffhead calibrate-detector --camera` and shipped as `diffhead/assets/detector_camera.json`.
* `cns[:<jitter_px>[:<mismatch>]]`: CNS's training augmentation on the current corners
  (uniform jitter, a share of the corners replaced by random image points each frame; the
  goal exact), for training the graph pair the way CNS does (`CNSAugmentation`).

The goal corners go through the same model as the current ones: the goal image is observed
(rendered and detected, or perturbed) once per episode. A model observes a subset of the envs
at a time (the restarted or still-active ones) and may keep per-env state across an episode.
A new model is one class with `observe` (and `reset` if it keeps state) plus one line in
`OBSERVATION_MODELS`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from importlib import resources
from pathlib import Path

import numpy as np

from diffhead.sim.board import TagBoard
from diffhead.sim.camera import Camera
from diffhead.sim.detect import DEFAULT_REFINE, REFINE_METHODS
from diffhead.sim.visibility import MIN_DEPTH, facing, in_view

__all__ = [
    "CNSAugmentation",
    "CNS_JITTER_PX",
    "CNS_MISMATCH",
    "DETECTOR_MODEL_FILE",
    "DetectorObservation",
    "DetectorParams",
    "ExactObservation",
    "GaussianObservation",
    "OBSERVATION_MODELS",
    "ObservationModel",
    "RANDOM_FEATURES",
    "REFERENCE_SIDE_PX",
    "RenderedObservation",
    "VARIANTS",
    "check_observation",
    "describe_observation",
    "legacy_observation",
    "make_observation",
    "register_variant",
]

DETECTOR_MODEL_FILE = "detector_model.json"
"""The shipped calibration of the `detector` model, in the package's `assets/` folder."""

REFERENCE_SIDE_PX = 64.0
"""Tag side (px) at which the `detector` model's component sigmas are given."""

RANDOM_FEATURES = 32
"""Random Fourier features per corner, axis and field component of the `detector` model."""


class ObservationModel:
    """Base of the observation models: exact projection with the in-view check.

    `observe(idx, T_wc, P, rng, goal)` returns normalized corners x (k, N, 2) (zeros where not
    observed) and ok (k, N) bool for the k envs `idx` of the batch at poses T_wc (k, 4, 4) with
    true camera-frame corners P (k, N, 3). `can_miss` says whether a corner inside the image can
    still go undetected (the world then counts consecutive lost frames as a feature loss); a
    model that cannot miss reports ok = `visibility.in_view`, which the world then reads as
    the in-view test of its step.
    """

    can_miss = False

    def __init__(self, board: TagBoard, camera: Camera, num_envs: int) -> None:
        self.board, self.camera, self.num_envs = board, camera, int(num_envs)

    @property
    def spec(self) -> str:
        """The name that rebuilds this model with `make_observation`."""
        raise NotImplementedError

    def to_dict(self) -> dict:
        """What a result or checkpoint records about the observations."""
        return {"name": self.spec}

    def reset(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        """New episodes start in envs `idx` (per-episode state is drawn here)."""

    def set_frame_period(self, dt: float) -> None:
        """The world's control period (s), one frame per step; a model with timing (exposure)
        checks and keeps it."""

    def observe(
        self,
        idx: np.ndarray,
        T_wc: np.ndarray,
        P: np.ndarray,
        rng: np.random.Generator,
        goal: bool,
    ) -> tuple[np.ndarray, np.ndarray]:
        ok = in_view(P, self.camera)
        x = P[..., :2] / np.where(ok, P[..., 2], 1.0)[..., None]
        return np.where(ok[..., None], x, 0.0), ok

    def close(self) -> None:
        """Release what the model holds (renderer clients); idempotent."""


class ExactObservation(ObservationModel):
    """The analytic projection: the corners a perfect detector would return."""

    @property
    def spec(self) -> str:
        return "exact"


class GaussianObservation(ObservationModel):
    """The projection plus i.i.d. N(0, std_px^2) pixel noise per corner, axis and frame;
    goal_std_px (default std_px) for the goal frame."""

    def __init__(
        self,
        board: TagBoard,
        camera: Camera,
        num_envs: int,
        std_px: float,
        goal_std_px: float | None = None,
    ) -> None:
        super().__init__(board, camera, num_envs)
        goal_std_px = std_px if goal_std_px is None else goal_std_px
        for name, value in (("std", std_px), ("goal std", goal_std_px)):
            if not (np.isfinite(value) and 0 <= value <= 100):
                raise ValueError(f"gaussian noise {name} must be pixels in [0, 100], got {value}")
        self.std_px, self.goal_std_px = float(std_px), float(goal_std_px)

    @property
    def spec(self) -> str:
        tail = "" if self.goal_std_px == self.std_px else f":{self.goal_std_px:g}"
        return f"gaussian:{self.std_px:g}{tail}"

    def to_dict(self) -> dict:
        return {"name": self.spec, "std_px": self.std_px, "goal_std_px": self.goal_std_px}

    def observe(self, idx, T_wc, P, rng, goal):
        x, ok = super().observe(idx, T_wc, P, rng, goal)
        f = np.array([self.camera.fx, self.camera.fy])
        std = self.goal_std_px if goal else self.std_px
        x = x + rng.normal(0.0, std, size=x.shape) / f
        return np.where(ok[..., None], x, 0.0), ok


CNS_JITTER_PX = 0.002 * 540.0
"""Half-width (px) of the `cns` model's uniform jitter: CNS's short-sequence training adds
U(-1, 1) x 0.002 in normalized coordinates at its focal length of 540 px (about 1.08 px; std
0.62 px)."""

CNS_MISMATCH = 0.1
"""Share of the corners the `cns` model replaces by a random image position each frame."""


class CNSAugmentation(ObservationModel):
    """CNS's training augmentation (hhcaz/CNS, `cns/sim/dataset.py`, short-sequence stage) on
    the current corners: uniform jitter U(-jitter_px, jitter_px) per corner and axis, and
    `int(mismatch x N)` of the corners in view replaced each frame by points drawn uniformly
    over the image (outliers, reported detected). The goal frame is exact, as in CNS. CNS's third
    augmentation, dropping regions of points, needs 64 points or more and is off on a board's
    4-16 corners, as it is in CNS for so few points."""

    def __init__(
        self,
        board: TagBoard,
        camera: Camera,
        num_envs: int,
        jitter_px: float = CNS_JITTER_PX,
        mismatch: float = CNS_MISMATCH,
    ) -> None:
        super().__init__(board, camera, num_envs)
        if not (np.isfinite(jitter_px) and 0 <= jitter_px <= 100):
            raise ValueError(f"cns jitter must be pixels in [0, 100], got {jitter_px}")
        if not (np.isfinite(mismatch) and 0 <= mismatch <= 1):
            raise ValueError(f"cns mismatch must be a share in [0, 1], got {mismatch}")
        self.jitter_px, self.mismatch = float(jitter_px), float(mismatch)

    @property
    def spec(self) -> str:
        return f"cns:{self.jitter_px:g}:{self.mismatch:g}"

    def to_dict(self) -> dict:
        return {"name": self.spec, "jitter_px": self.jitter_px, "mismatch": self.mismatch}

    def observe(self, idx, T_wc, P, rng, goal):
        x, ok = super().observe(idx, T_wc, P, rng, goal)
        if goal:
            return x, ok
        cam = self.camera
        f = np.array([cam.fx, cam.fy])
        x = x + rng.uniform(-self.jitter_px, self.jitter_px, size=x.shape) / f
        k, n = ok.shape
        swapped = int(self.mismatch * n)
        if swapped:  # among the corners in view: `ok` stays the in-view test the world reads
            rows = np.repeat(np.arange(k), swapped)
            cols = np.argsort(np.where(ok, rng.random((k, n)), 2.0), axis=1)[:, :swapped].ravel()
            uv = rng.uniform((0.0, 0.0), (cam.width - 1.0, cam.height - 1.0), size=(len(rows), 2))
            x[rows, cols] = (uv - (cam.cx, cam.cy)) / f
        return np.where(ok[..., None], x, 0.0), ok


class RenderedObservation(ObservationModel):
    """Each frame rendered by PyBullet (`PyBulletScene`) and detected by `TagDetector`."""

    can_miss = True

    def __init__(
        self,
        board: TagBoard,
        camera: Camera,
        num_envs: int,
        refine: str = DEFAULT_REFINE,
        supersample: int = 1,
    ) -> None:
        super().__init__(board, camera, num_envs)
        from diffhead.sim.detect import TagDetector
        from diffhead.sim.render import PyBulletScene

        self.refine, self.supersample = refine, int(supersample)
        self._detector = TagDetector(board, refine=refine)
        self._scene = PyBulletScene(board, camera, supersample=self.supersample)

    @property
    def spec(self) -> str:
        tail = f":{self.supersample}" if self.supersample != 1 else ""
        return f"rendered:{self.refine}{tail}"

    def to_dict(self) -> dict:
        return {"name": self.spec, "refine": self.refine, "supersample": self.supersample}

    def observe(self, idx, T_wc, P, rng, goal):
        k, N = len(T_wc), self.board.num_points
        uv, ok = np.zeros((k, N, 2)), np.zeros((k, N), dtype=bool)
        for i in range(k):
            uv[i], ok[i] = self._detector.detect_points(self._scene.render(T_wc[i]))
        ok &= np.all(np.isfinite(uv), axis=-1)
        x = self.camera.normalize(np.where(ok[..., None], uv, 0.0))
        return np.where(ok[..., None], x, 0.0), ok

    def close(self) -> None:
        self._scene.close()


class DetectorObservation(ObservationModel):
    """A calibrated model of the rendered detector's corner error (see `DetectorParams`).

    Detected corner (px) = true projection + bias + the corner's radial and tangential error
    (directions from its tag's centre), drawn per episode from Gaussian random fields: for each
    tag, 8 independent fields (radial and tangential for each corner) evaluated at the view
    coordinate z = (corner px, tag centre px) and mixed with the Cholesky factor of the
    calibrated 8x8 within-tag correlation (a detector's corners of one tag are not
    independent: their radial errors nearly keep the tag's size). Each field is a sum of
    components with squared-exponential covariance sigma^2 exp(-|z - z'|^2 / (2 length^2)),
    realized with RANDOM_FEATURES random Fourier features, and scaled by
    (REFERENCE_SIDE_PX / side)^side_exponent with `side` the tag's mean side in px (smaller
    tags in the image have larger corner errors). So the error is a fixed function of
    the view within an episode (the same pose gives the same corners, as a renderer and a
    detector do; at the goal pose the current and the goal corners agree exactly), correlated
    between nearby views and independent between tags and episodes. A tag is missed when one
    of its corners is within `border_px` of the image edge or its mean side is under
    `min_side_px`.
    """

    can_miss = True

    def __init__(
        self,
        board: TagBoard,
        camera: Camera,
        num_envs: int,
        params: DetectorParams,
        source: str | None = None,
    ) -> None:
        super().__init__(board, camera, num_envs)
        self.params, self.source = params, source
        B, T, M, C = self.num_envs, board.num_tags, RANDOM_FEATURES, len(params.components)
        self._omega = np.zeros((B, C, T, 8, M, 4))
        self._phase = np.zeros((B, C, T, 8, M))
        self._amp = np.zeros((B, C, T, 8, M))
        self._sigma = np.array([c["sigma_px"] for c in params.components])
        self._length = np.array([c["length_px"] for c in params.components])
        self._mix = np.linalg.cholesky(np.asarray(params.tag_correlation) + 1e-9 * np.eye(8))

    @property
    def spec(self) -> str:
        return "detector" if self.source is None else f"detector:{self.source}"

    def to_dict(self) -> dict:
        return {"name": self.spec, "params": self.params.to_dict()}

    def reset(self, idx, rng):
        k, T, M, C = len(idx), self.board.num_tags, RANDOM_FEATURES, len(self._length)
        omega = rng.normal(size=(k, C, T, 8, M, 4))
        self._omega[idx] = omega / self._length[None, :, None, None, None, None]
        self._phase[idx] = rng.uniform(0.0, 2 * np.pi, size=(k, C, T, 8, M))
        self._amp[idx] = rng.normal(size=(k, C, T, 8, M))

    def error_px(self, idx: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(k, N, 2) modelled detector error (px) for true corners uv (k, N, 2) of envs idx."""
        k = len(uv)
        tags = uv.reshape(k, -1, 4, 2)
        centre = tags.mean(axis=2, keepdims=True)
        z = np.concatenate([tags, np.broadcast_to(centre, tags.shape)], axis=-1)  # (k, T, 4, 4)
        z8 = np.concatenate([z, z], axis=2)  # field j lives at corner j % 4
        arg = np.einsum("kctjmd,ktjd->kctjm", self._omega[idx], z8) + self._phase[idx]
        fields = (self._amp[idx] * np.cos(arg)).sum(-1) * np.sqrt(2.0 / RANDOM_FEATURES)
        w = np.einsum("kctj,c->ktj", fields, self._sigma) @ self._mix.T  # (k, T, 8)
        side = np.linalg.norm(np.roll(tags, -1, axis=2) - tags, axis=-1).mean(-1)  # (k, T)
        scale = (REFERENCE_SIDE_PX / np.maximum(side, 1.0)) ** self.params.side_exponent
        w = w * scale[..., None]
        radial = tags - centre
        radial = radial / np.maximum(np.linalg.norm(radial, axis=-1, keepdims=True), 1e-9)
        tangential = np.stack([-radial[..., 1], radial[..., 0]], axis=-1)
        e = w[..., :4, None] * radial + w[..., 4:, None] * tangential
        return e.reshape(k, -1, 2) + np.asarray(self.params.bias_px)

    def observe(self, idx, T_wc, P, rng, goal):
        p = self.params
        front = P[..., 2] >= MIN_DEPTH
        uv = self.camera.to_pixels(P[..., :2] / np.where(front, P[..., 2], 1.0)[..., None])
        tags = uv.reshape(len(uv), -1, 4, 2)
        side = np.linalg.norm(np.roll(tags, -1, axis=2) - tags, axis=-1).mean(-1)  # (k, tags)
        inside = self.camera.in_image(uv, p.border_px) & front & facing(P)
        seen = inside.reshape(len(uv), -1, 4).all(-1) & (side >= p.min_side_px)
        ok = np.repeat(seen, 4, axis=1)
        x = self.camera.normalize(uv + self.error_px(idx, uv))
        return np.where(ok[..., None], x, 0.0), ok


class DetectorParams:
    """The calibrated parameters of the `detector` model (JSON, validated field by field).

    bias_px: (2,) mean corner error (u, v) in pixels (a refinement's pixel convention shows up
        here; it is the same for the current and the goal corners, so it mostly cancels).
    components: list of {"sigma_px": s, "length_px": l}: the random fields' components (std
        in px of a corner's radial or tangential error for a tag of REFERENCE_SIDE_PX side,
        correlation length in px of the 4-D view coordinate).
    side_exponent: the error std scales as (REFERENCE_SIDE_PX / side)^side_exponent.
    tag_correlation: 8x8 correlation of one tag's errors, ordered (radial of corners 0-3,
        tangential of corners 0-3), corners in the board's order.
    border_px: a tag with a corner closer than this to the image edge is not detected
        (negative: that far outside the image; a detector extrapolates a cut-off corner from
        the tag's edges).
    min_side_px: a tag whose mean side is shorter than this is not detected.
    refine, supersample: the detector configuration it was calibrated on.
    calibration: free-form record of how it was fitted (command, frames, seeds, boards).
    """

    FIELDS = (
        "bias_px",
        "components",
        "side_exponent",
        "tag_correlation",
        "border_px",
        "min_side_px",
        "refine",
        "supersample",
        "calibration",
    )

    def __init__(self, d: dict, source: str = "detector model") -> None:
        if not isinstance(d, dict):
            raise ValueError(f"{source}: a detector model must be a JSON object, got {type(d)}")
        unknown, missing = set(d) - set(self.FIELDS), set(self.FIELDS) - set(d) - {"calibration"}
        if unknown or missing:
            raise ValueError(
                f"{source}: unknown fields {sorted(unknown)}, missing fields "
                f"{sorted(missing)}; the fields are {', '.join(self.FIELDS)}"
            )
        self.bias_px = _floats(d["bias_px"], 2, "bias_px", source, bound=5.0)
        comps = d["components"]
        if not isinstance(comps, list) or not 1 <= len(comps) <= 4:
            raise ValueError(f"{source}: components must be a list of 1 to 4 objects")
        self.components = []
        for i, c in enumerate(comps):
            if not isinstance(c, dict) or set(c) != {"sigma_px", "length_px"}:
                raise ValueError(f"{source}: components[{i}] must have exactly sigma_px, length_px")
            sigma, length = _floats(
                [c["sigma_px"], c["length_px"]], 2, f"components[{i}]", source, bound=1e4
            )
            if not (0 <= sigma <= 10 and length > 0):
                raise ValueError(
                    f"{source}: components[{i}] needs 0 <= sigma_px <= 10 and "
                    f"length_px > 0, got {sigma}, {length}"
                )
            self.components.append({"sigma_px": sigma, "length_px": length})
        corr = d["tag_correlation"]
        rows = (
            [_floats(r, 8, f"tag_correlation[{i}]", source, bound=1.0) for i, r in enumerate(corr)]
            if isinstance(corr, list) and len(corr) == 8
            else None
        )
        if rows is None:
            raise ValueError(f"{source}: tag_correlation must be an 8x8 list of lists")
        c = np.array(rows)
        if not (
            np.allclose(c, c.T)
            and np.allclose(np.diag(c), 1.0)
            and np.linalg.eigvalsh(c).min() > -1e-9
        ):
            raise ValueError(
                f"{source}: tag_correlation must be a symmetric positive "
                "semi-definite matrix with a unit diagonal"
            )
        self.tag_correlation = rows
        self.side_exponent = _floats([d["side_exponent"]], 1, "side_exponent", source, 3.0)[0]
        self.border_px = _floats([d["border_px"]], 1, "border_px", source, bound=50.0)[0]
        self.min_side_px = _floats([d["min_side_px"]], 1, "min_side_px", source, bound=1e3)[0]
        if self.min_side_px < 0:
            raise ValueError(f"{source}: min_side_px must be >= 0, got {self.min_side_px}")
        if d["refine"] not in REFINE_METHODS:
            raise ValueError(
                f"{source}: refine must be one of {REFINE_METHODS}, got {d['refine']!r}"
            )
        self.refine = d["refine"]
        if (
            not isinstance(d["supersample"], int)
            or isinstance(d["supersample"], bool)
            or d["supersample"] < 1
        ):
            raise ValueError(f"{source}: supersample must be an int >= 1, got {d['supersample']}")
        self.supersample = d["supersample"]
        self.calibration = d.get("calibration", {})

    def to_dict(self) -> dict:
        return {name: getattr(self, name) for name in self.FIELDS}

    @classmethod
    def load(cls, path: str | Path | None = None) -> DetectorParams:
        """The parameters in `path`, or the shipped calibration when None."""
        if path is None:
            text = resources.files("diffhead").joinpath("assets", DETECTOR_MODEL_FILE).read_text()
            return cls(json.loads(text), source=f"shipped {DETECTOR_MODEL_FILE}")
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (FileNotFoundError, IsADirectoryError):
            raise ValueError(f"detector model file {path} does not exist") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"detector model file {path} is not valid JSON: {err}") from None
        return cls(d, source=str(path))


def _floats(value, n: int, name: str, source: str, bound: float) -> list[float]:
    """`value` as n finite floats of magnitude <= bound, else ValueError naming the field."""
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ValueError(f"{source}: {name} must be a list of {n} numbers, got {value!r}") from None
    if len(out) != n or not all(np.isfinite(v) and abs(v) <= bound for v in out):
        raise ValueError(
            f"{source}: {name} must be {n} finite numbers within +-{bound}, got {value!r}"
        )
    return out


def _gaussian(board, camera, num_envs, arg):
    if arg is None:
        raise ValueError(
            "gaussian needs its std in pixels, e.g. 'gaussian:0.5' or "
            "'gaussian:0.5:0' (no goal noise)"
        )
    parts = arg.split(":")
    try:
        if len(parts) > 2:
            raise ValueError
        values = [float(v) for v in parts]
    except ValueError:
        raise ValueError(f"gaussian takes '<px>[:<goal_px>]' in pixels, got {arg!r}") from None
    return GaussianObservation(board, camera, num_envs, *values)


def _cns(board, camera, num_envs, arg):
    try:
        values = [float(v) for v in arg.split(":")] if arg else []
        if len(values) > 2:
            raise ValueError
    except ValueError:
        raise ValueError(f"cns takes '[<jitter_px>[:<mismatch>]]', got {arg!r}") from None
    return CNSAugmentation(board, camera, num_envs, *values)


def _rendered_args(arg: str | None) -> tuple[str, int]:
    """(refine, supersample) of 'rendered[:<refine>[:<supersample>]]', validated."""
    refine, _, supersample = (arg or DEFAULT_REFINE).partition(":")
    if refine not in REFINE_METHODS:
        raise ValueError(
            f"unknown refine {refine!r} in 'rendered:{arg}'; valid: {', '.join(REFINE_METHODS)}"
        )
    if supersample and not (supersample.isdigit() and int(supersample) >= 1):
        raise ValueError(f"rendered supersample must be an int >= 1, got {supersample!r}")
    return refine, int(supersample or 1)


VARIANTS: dict[tuple[str, str], tuple[Callable[..., ObservationModel], Callable | None]] = {}
"""(model, variant) -> (factory(board, camera, num_envs, tail or None), describe(tail) or None):
the names '<model>:<variant>[:<tail>]' that a module defines beside a model, e.g.
'rendered:camera' (`diffhead.sim.camera_model`) and 'detector:camera'
(`diffhead.sim.camera_detector`), which register here as `diffhead.sim` imports them.
`describe(tail)` validates and returns the record without building the model (a renderer);
None: the model's own `to_dict()`."""


def register_variant(model: str, variant: str, factory, describe=None) -> None:
    """Name '<model>:<variant>[:<tail>]' (see `VARIANTS`)."""
    VARIANTS[(model, variant)] = (factory, describe)


def _variant(name: str, arg: str | None):
    """(factory, describe, tail or None) of the registered variant `arg` names, else None."""
    if arg is None:
        return None
    head, _, tail = arg.partition(":")
    entry = VARIANTS.get((name, head))
    return None if entry is None else (*entry, tail or None)


def _rendered(board, camera, num_envs, arg):
    variant = _variant("rendered", arg)
    if variant is not None:
        return variant[0](board, camera, num_envs, variant[2])
    return RenderedObservation(board, camera, num_envs, *_rendered_args(arg))


def _detector(board, camera, num_envs, arg):
    variant = _variant("detector", arg)
    if variant is not None:
        return variant[0](board, camera, num_envs, variant[2])
    return DetectorObservation(board, camera, num_envs, DetectorParams.load(arg), source=arg)


def _exact(board, camera, num_envs, arg):
    if arg is not None:
        raise ValueError(f"'exact' takes no parameter, got 'exact:{arg}'")
    return ExactObservation(board, camera, num_envs)


OBSERVATION_MODELS: dict[str, Callable[..., ObservationModel]] = {
    "exact": _exact,
    "gaussian": _gaussian,
    "rendered": _rendered,
    "detector": _detector,
    "cns": _cns,
}
"""Model name -> factory(board, camera, num_envs, parameter string or None)."""


def make_observation(
    spec: str | ObservationModel, board: TagBoard, camera: Camera, num_envs: int
) -> ObservationModel:
    """The observation model `spec` names ("exact", "gaussian:0.5", "rendered",
    "rendered:subpix:2", "detector", "detector:my_model.json", "rendered:camera",
    "rendered:camera:latency=2", "detector:camera"); see the module doc."""
    if isinstance(spec, ObservationModel):
        if spec.num_envs != num_envs or spec.board != board or spec.camera != camera:
            raise ValueError(
                f"observation model {spec.spec!r} was built for {spec.num_envs} envs and "
                "another board or camera; build it for this world or pass its name"
            )
        return spec
    if not isinstance(spec, str):
        raise ValueError(f"observation must be a model name string, got {spec!r}")
    name, sep, arg = spec.partition(":")
    if name not in OBSERVATION_MODELS:
        raise ValueError(
            f"unknown observation model {spec!r}; valid: exact, "
            "gaussian:<px>[:<goal_px>], "
            "rendered[:<refine>[:<supersample>]], detector[:<path>], "
            "rendered:camera[:<key>=<value>...], detector:camera[:<key>=<value>...], "
            "cns[:<jitter_px>[:<mismatch>]]"
        )
    return OBSERVATION_MODELS[name](board, camera, num_envs, arg if sep else None)


def legacy_observation(pixel_noise: float | None = None, render: bool | None = None) -> str:
    """The observation model that reproduces 0.1's `pixel_noise=` / `render=` exactly: noise
    on the current corners only (`gaussian:<px>:0`), rendering with 0.1's `subpix`
    refinement. Used by the deprecated arguments and to read configs saved by 0.1."""
    if render:
        if pixel_noise:
            raise ValueError("pixel noise on rendered frames is not an observation model")
        return "rendered:subpix"
    if not pixel_noise:
        return "exact"
    if not (np.isfinite(pixel_noise) and pixel_noise >= 0):
        raise ValueError(f"pixel_noise must be a std >= 0 in pixels, got {pixel_noise}")
    return f"gaussian:{float(pixel_noise):g}:0"


def describe_observation(spec: str) -> dict:
    """What a run records about an observation model: its `to_dict()` (for `detector`, the
    calibrated parameters in force; for a camera, its every parameter), without starting a
    renderer."""
    if isinstance(spec, str):
        name, _, arg = spec.partition(":")
        variant = _variant(name, arg or None)
        if variant is not None and variant[1] is not None:
            return variant[1](variant[2])
        if name == "rendered":
            refine, supersample = _rendered_args(arg or None)
            return {"name": spec, "refine": refine, "supersample": supersample}
    return make_observation(spec, TagBoard(), Camera(), 1).to_dict()


def check_observation(spec: str) -> str:
    """Validate an observation name without starting a renderer; returns it unchanged."""
    name, _, arg = spec.partition(":") if isinstance(spec, str) else ("", "", "")
    variant = _variant(name, arg or None)
    if variant is not None and variant[1] is not None:
        variant[1](variant[2])
    elif name == "rendered":
        _rendered_args(arg or None)
    else:
        make_observation(spec, TagBoard(), Camera(), 1)
    return spec
