"""`ServoPolicy`: an encoder, a decoder and a receding-horizon action queue.

The network parts (encoder, decoder) are stateless modules; everything that carries over
between control steps (the action queue, a recurrent encoder's state, the sampling generator)
lives here, in the thin policy wrapper, and `reset(mask)` clears it per environment.
"""

from __future__ import annotations

import os
import warnings
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import nn

from diffhead._checks import MAX_HORIZON, check_keys, check_size
from diffhead.deploy import ActionQueue, residual_base
from diffhead.obs import ServoObs
from diffhead.registry import DECODERS, ENCODERS, Decoder, Encoder
from diffhead.serialization import (
    check_state_dict,
    checkpoint_paths,
    load_state_dict_strict,
    naming_file,
    read_checkpoint,
    save_checkpoint,
)

from .compiled import BACKENDS, CompiledPlan, compile_plan, graph_inputs, reader_name
from .decoders import set_samples
from .deploy import export_onnx

__all__ = [
    "CHECKPOINT_FORMAT",
    "ServoPolicy",
    "obs_to_tensors",
    "shipped_checkpoints",
]

CHECKPOINT_FORMAT = "diffhead.policy/1"
_REQUIRED = ("format", "encoder", "decoder", "n_act")  # the keys of a policy config
# "weights_sha256": the weights file's checksum in a policy JSON, checked by `load` (serialization)
_OPTIONAL = ("board", "seed", "meta", "residual", "weights_sha256", "deploy", "card")
SAFETY_FILTERS = ("visibility",)
"""`ServoPolicy.safety` choices: "visibility" (`control.VisibilityFilter`, every corner kept
10 px inside the image and the camera above the board's face, from PnP on the corners)."""
CARD_KEYS = ("reads", "purpose", "measured", "command")
"""A checkpoint's card: what it reads, what it is for, its measured success rate and the
command that measured it (one line each)."""
_KEEP = object()  # `load(safety=)` default: the checkpoint's own setting


def obs_to_tensors(obs: ServoObs, dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    """The network view of a ServoObs: float tensors, plus `valid` as bool. Privileged fields
    come along when present (an encoder that does not read them ignores them)."""
    out = {"valid": torch.as_tensor(np.asarray(obs.valid, dtype=bool))}
    for key in ("current", "desired", "pose", "points_star", "distance"):
        value = getattr(obs, key)
        if value is not None:
            out[key] = torch.as_tensor(np.asarray(value), dtype=dtype)
    return out


def shipped_checkpoints() -> list[str]:
    """Names of the checkpoints shipped inside the package (`ServoPolicy.load(name)`)."""
    folder = resources.files("diffhead") / "checkpoints"
    return sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json"))


class ServoPolicy(nn.Module):
    """encoder + decoder as a servo policy: `reset(mask)`, `act(obs) -> twist (B, 6)`.

    Every `n_act` control steps an environment samples a new chunk of `horizon` twists and
    executes its first `n_act` (receding horizon); in between, `act` pops the queue. Default
    n_act = max(1, horizon // 2), as in Diffusion Policy (plan 16, execute 8): half a chunk is
    executed open-loop, the rest is replanned with fresh observations.

    An environment whose points the encoder cannot use (e.g. the tag is not detected: a corner
    encoder needs all four corners) gets a zero twist and replans as soon as it sees again.

    Args:
        encoder: a `diffhead.registry.Encoder` (e.g. a `diffhead.backbones` encoder).
        decoder: a `diffhead.registry.Decoder` (DiffusionDecoder, RegressionDecoder, ...)
            reading the encoder's feature width.
        n_act: actions executed per plan, 1 <= n_act <= horizon.
        board: the TagBoard config (dict) the policy was trained on, read by `evaluate`.
        seed: seeds the sampling noise of `act` (reproducible rollouts).
        meta: free JSON-ready facts saved with the checkpoint (training config, figures).
        residual: None, or an image-only controller (`control.IMAGE_ONLY`, e.g. "pnp-hybrid")
            whose twist act() adds to the decoder's: the network then plans a correction of
            that law (residual policy learning), which a trainer labels as the expert's chunk
            minus the law's (`diffhead.train.Collector`). The law runs on every control step
            on the board `board` names; the checkpoint records it, so a loaded policy is never
            the correction alone.
    """

    def __init__(
        self,
        encoder: Encoder,
        decoder: Decoder,
        *,
        n_act: int | None = None,
        board: dict | None = None,
        seed: int = 0,
        meta: dict | None = None,
        residual: str | None = None,
    ) -> None:
        super().__init__()
        for part, value, protocol in (("encoder", encoder, Encoder), ("decoder", decoder, Decoder)):
            if not isinstance(value, nn.Module) or not isinstance(value, protocol):
                raise TypeError(
                    f"{part} must be an nn.Module implementing "
                    f"diffhead.registry.{protocol.__name__}, got "
                    f"{type(value).__name__}"
                )
        self.encoder = encoder
        if any(m is decoder for m in encoder.modules()):
            # a user's net holds its decoder (`from_net`): the state dict keeps it once, under
            # the encoder, and casts, copies and train()/eval() reach it through the net
            self.__dict__["decoder"] = decoder
        else:
            self.decoder = decoder
        if decoder.in_features != encoder.feature_dim:
            raise ValueError(
                f"decoder expects {decoder.in_features}-d features but the encoder makes "
                f"{encoder.feature_dim}"
            )
        self.horizon = int(decoder.horizon)
        n_act = max(1, self.horizon // 2) if n_act is None else int(n_act)
        if not 1 <= n_act <= self.horizon:
            raise ValueError(f"n_act must be in [1, horizon={self.horizon}], got {n_act}")
        self.n_act, self.board, self.seed = n_act, board, int(seed)
        self.meta = dict(meta or {})
        self.generator = torch.Generator().manual_seed(self.seed)
        self._queue = ActionQueue(n_act)
        self._state = None  # the encoder's recurrent state, None = new targets
        self.compiled: CompiledPlan | None = None  # set by `compile`
        self.residual = residual
        self.residual_base = None if residual is None else residual_base(residual, board)
        self.safety = None
        self.corner_filter = None
        self.card: dict | None = None  # set by `load` from the checkpoint, saved with it

    def __repr__(self) -> str:
        head = getattr(self.decoder, "head", None)
        what = type(self.decoder).__name__
        if head is not None:
            c = head.config
            what += f"({c.objective}" + (f", {c.sampler} {c.steps}" if c.steps else "") + ")"
        name = getattr(self, "name", None)
        return (
            f"ServoPolicy({name + ': ' if name else ''}{type(self.encoder).__name__}, {what}, "
            f"horizon={self.horizon}, n_act={self.n_act}"
            + (f", residual on {self.residual}" if self.residual else "")
            + (", corner filter" if self._corner_filter is not None else "")
            + ")"
        )

    @property
    def n_obs(self) -> int:
        return int(self.encoder.n_obs)

    # ---- the policy interface -------------------------------------------------------------
    def reset(self, mask: np.ndarray | None = None) -> None:
        """Start new episodes: all (mask None) or those with mask[i] True (B,) bool.

        `reset()` (no mask) also frees the batch size: the next act() may bring any number
        of envs, whereas act() between resets refuses a batch of another size (ValueError).
        A corner filter forgets those envs' estimates.
        """
        if self._corner_filter is not None:
            self._corner_filter.reset(None if mask is None else np.asarray(mask))
        if mask is None or self._queue.next is None:
            self._queue.clear()
            self._state = None
            if mask is None:
                self.generator.manual_seed(self.seed)
            return
        mask = np.asarray(mask)
        self._queue.expire(mask)
        if self._state is not None:
            self._state = self.encoder.reset_state(self._state, torch.from_numpy(mask))

    def _check(self, obs: ServoObs) -> None:
        """The one validation of an act() call: everything below trusts its tensors."""
        if not isinstance(obs, ServoObs):
            raise TypeError(f"act() needs a ServoObs, got {type(obs).__name__}")
        obs.validate()
        if obs.n_obs != self.n_obs:
            raise ValueError(f"this policy reads n_obs={self.n_obs} frames, got {obs.n_obs}")
        n = self.encoder.n_points
        if n is not None and obs.n_points != n:
            raise ValueError(f"this policy reads {n} points per frame, got {obs.n_points}")
        if self.compiled is not None:
            self._check_compiled(obs.batch_size)

    @torch.no_grad()
    def act(self, obs: ServoObs, *, observed: bool = False) -> np.ndarray:
        """Twists (B, 6) float64 in the camera frame (m/s, rad/s) for a batch of observations.

        observed=True: obs is already what `observe` returned for this step (the online
        collector, which stores it), so a pose estimate is not solved a second time."""
        self._check(obs)
        if not observed:
            obs = self.observe(obs)
        if self._queue.start(obs.batch_size):
            self._state = None
        if self.compiled is not None and self.compiled.inputs:
            twist = self._act_compiled(obs)
        else:
            twist = self._act_eager(obs)
        if self.residual_base is not None:
            twist = twist + self.residual_base.act(obs)
        if self._safety is not None:
            twist = self._safety.filter(twist, obs)
        self.executed(twist)  # what act() returns is what runs unless the caller says otherwise
        return twist

    def executed(self, twist: np.ndarray) -> None:
        """The twists (B, 6) (m/s, rad/s) the robot executed this step, where they differ from
        what act() returned (a speed clamp, a saturating joint, an expert taking over): the
        corner filter predicts the next frame from them. Nothing to do without one."""
        if self._corner_filter is not None:
            self._corner_filter.commanded(twist)

    @property
    def corner_filter(self) -> dict | None:
        """The filter the current corners pass through before anything of the policy reads
        them: None (default), or the settings of a `control.filtered.CornerFilter` on the
        policy's board (`{}` for its defaults; `{"latency": 1}` for a camera whose corners
        are a frame old). The network, the residual law and the safety filter then read the
        corners projected at the filtered pose of the board, which averages a camera's
        per-frame jitter over frames. A deployment setting: saved in the checkpoint and set
        again by `load`. Each act() (or `observe`) is then one frame of a stream: call it once
        per step, and `executed` where the robot did not run the twist act() returned.
        Only for policies of one frame (`n_obs` 1)."""
        f = self.__dict__.get("_corner_filter")
        return None if f is None else f.settings()

    @corner_filter.setter
    def corner_filter(self, settings: dict | None) -> None:
        if settings is not None:
            if not isinstance(settings, dict):
                raise TypeError(
                    f"corner_filter must be None or a dict of CornerFilter settings, got "
                    f"{type(settings).__name__}"
                )
            if self.n_obs != 1:
                raise ValueError(
                    f"a corner filter needs a policy of one frame (n_obs 1); this one reads "
                    f"{self.n_obs}"
                )
            from diffhead.control.filtered import CornerFilter

            settings = CornerFilter(self.board, **settings)
        self.__dict__["_corner_filter"] = settings

    @property
    def safety(self) -> str | None:
        """The safety filter act() passes its twists through: None, or a name in
        `SAFETY_FILTERS` ("visibility": `control.VisibilityFilter` on the policy's board).
        A deployment setting: saved in the checkpoint and set again by `load`."""
        return self._safety_name

    @safety.setter
    def safety(self, name: str | None) -> None:
        if name is not None and name not in SAFETY_FILTERS:
            raise ValueError(
                f"safety must be None or one of {', '.join(SAFETY_FILTERS)}, got {name!r}"
            )
        from diffhead.control import VisibilityFilter

        self.__dict__["_safety_name"] = name
        self.__dict__["_safety"] = (
            None if name is None else VisibilityFilter(None, board=self.board)
        )

    def deploy_settings(self) -> dict:
        """The settings this policy acts with beyond its weights, as the checkpoint keeps them
        ("deploy"): draws averaged per plan (`decoder.samples`), the sampler overrides
        (`decoder.sampling`) and the safety filter; the defaults are left out."""
        out: dict = {}
        if getattr(self.decoder, "samples", 1) != 1:
            out["samples"] = self.decoder.samples
        if getattr(self.decoder, "sampling", None):
            out["sampling"] = dict(self.decoder.sampling)
        if self.safety is not None:
            out["safety"] = self.safety
        corner_filter = self.corner_filter  # a dict made from the filter on each read
        if corner_filter is not None:
            out["corner_filter"] = corner_filter
        return out

    def apply_deploy_settings(self, settings: dict) -> None:
        """Set what `deploy_settings` returns (strict: unknown keys refused)."""
        check_keys(
            settings, "deploy settings", (), ("samples", "sampling", "safety", "corner_filter")
        )
        if "samples" in settings:
            set_samples(self.decoder, settings["samples"])
        if "sampling" in settings:
            sampling = settings["sampling"]
            head = getattr(self.decoder, "head", None)
            if not isinstance(sampling, dict) or head is None:
                raise ValueError(f"sampling must be a JSON object for a head, got {sampling!r}")
            head.resolve(**sampling)  # a ValueError naming a bad override
            self.decoder.sampling = dict(sampling)
        if "safety" in settings:
            self.safety = settings["safety"]
        if "corner_filter" in settings:
            self.corner_filter = settings["corner_filter"]

    def _act_eager(self, obs: ServoObs) -> np.ndarray:
        x = obs_to_tensors(obs, self._dtype())
        ok = self.encoder.can_act(x["valid"]).numpy()
        need = self._queue.due(ok)
        stateful = self._state is not None or self.encoder.stateful
        if stateful:  # a recurrent encoder sees every frame
            feature, self._state = self.encoder(x, self._state)
        if need.any():
            idx = torch.from_numpy(np.flatnonzero(need))
            every = bool(need.all())  # the common case: no subset copies
            sub = x if every else {k: v[idx] for k, v in x.items()}
            if stateful:
                feat = feature if every else feature[idx]
            else:
                feat = self.encoder(sub, None)[0]
            chunk = self._sample(feat) * self.encoder.twist_scale(sub)[:, None, :]
            self._queue.fill(need, chunk[:, : self.n_act].double().numpy())
        return self._queue.pop(ok)

    def observe(self, obs: ServoObs) -> ServoObs:
        """The observation as the network reads it: its corners through the corner filter
        when the policy has one (`corner_filter`: a frame of a stream, once per step); for an
        encoder that estimates the pose from the corners (`CornerEncoder(pose_points=...)`),
        `pose` replaced by that estimate; obs itself otherwise. The online collector stores
        what this returns."""
        if self._corner_filter is not None:
            obs = self._corner_filter(obs)
        estimate = getattr(self.encoder, "estimate_pose", None)
        return obs if estimate is None else estimate(obs)

    def _sample(self, feature: torch.Tensor) -> torch.Tensor:
        """Twist chunk (B, H, 6) from the decoder, with the policy's generator when it has one."""
        if self.compiled is not None:
            return self._sample_compiled(feature)
        return self.decoder.sample(feature, generator=self.generator)

    # ---- compiled planning -----------------------------------------------------------------
    def compile(self, batch_size: int = 1, backend: str = "jit") -> ServoPolicy:
        """Replace each plan (encoder, sample and decode) by a compiled graph for `batch_size`
        envs.

        The graph (`adapters.compiled.ActGraph`) runs the encoder, the sampler unrolled for the
        decoder's current steps and the codec, and takes the initial noise as an input; act()
        draws that noise from the policy's generator exactly as the eager path does, so both
        give the same twists for the same seed (to float rounding). A recurrent encoder
        (GraphVS) keeps running eagerly in front of a compiled `PlanGraph` of its decoder.
        The compiled policy accepts only observations of `batch_size` envs in the dtype it was
        built in, and refuses to run after `decoder.sampling` changed (ValueError, never a
        silent fallback). When only some envs need a plan, their rows are padded to
        `batch_size` and the rest discarded. The weights are frozen into the graph: compile
        again after training. `compile(None)` goes back to the eager path. backend: "jit"
        (torch.jit trace, freeze, optimize: a second) or "aoti" (AOTInductor, a minute or
        more, falls back to "jit" with a warning when no C++ compiler is found;
        `policy.compiled.backend` says which ran). Returns self.

        An empty batch (B = 0) plans nothing and gives (0, 6) twists, as the eager path does.
        A compiled policy never runs on weights other than those it was compiled from: once a
        weight changed (`load_state_dict`, an optimizer or EMA step, a cast, a swapped
        encoder or decoder), act() refuses with "call policy.compile() again" (ValueError)
        rather than follow them (see `adapters.compiled.WeightStamp` for what it sees).
        """
        if batch_size is None:
            self.compiled = None
            return self
        if backend not in BACKENDS:
            raise ValueError(f"unknown compile backend {backend!r}; valid: {', '.join(BACKENDS)}")
        self.compiled = compile_plan(self, batch_size, self._dtype(), backend)
        # a weight whose dtype tells each act() whether the policy was cast since (casts
        # change a parameter's data in place; walking every parameter per act() costs more),
        # kept outside the module tree so it is no parameter of the policy's
        self.__dict__["_dtype_probe"] = next(iter(self.decoder.parameters()), None)
        return self

    def _check_compiled(self, batch: int) -> None:
        c = self.compiled
        if batch != c.batch_size and batch:  # an empty batch plans nothing: (0, 6) out
            raise ValueError(
                f"this policy was compiled for batch_size={c.batch_size}, got {batch} envs; "
                f"call policy.compile({batch}) or compile(None)"
            )
        probe = self._dtype_probe
        if probe is not None and probe.dtype != c.dtype:
            raise ValueError(
                f"this policy was compiled for {c.dtype}, its weights are now {probe.dtype}; "
                "call policy.compile() again"
            )
        if c.weights is not None and c.weights.changed():
            raise ValueError(
                "the policy's weights changed since compile() (load_state_dict, an optimizer "
                "step, a swapped module); its graph holds the old ones: call "
                "policy.compile() again"
            )
        head = getattr(self.decoder, "head", None)
        if head is not None and head.resolve(**self.decoder.sampling) != c.plan:
            raise ValueError(
                f"decoder.sampling changed since compile() (compiled plan {c.plan}); "
                "call policy.compile() again"
            )
        if getattr(self.decoder, "samples", 1) != c.samples:
            raise ValueError(
                f"decoder.samples changed since compile() (compiled for {c.samples} draws "
                "per row); call policy.compile() again"
            )

    def _act_compiled(self, obs: ServoObs) -> np.ndarray:
        """act() through a compiled ActGraph: the observation rows of the envs due for a plan
        (padded to the compiled batch) and their noise in, twists out."""
        c = self.compiled
        ok = self.encoder.can_act(torch.from_numpy(np.asarray(obs.valid, dtype=bool))).numpy()
        need = self._queue.due(ok)
        if need.any():
            rows = np.flatnonzero(need)
            n = len(rows)
            tensors = [
                torch.from_numpy(a)
                for a in graph_inputs(obs, rows, c.inputs, c.dtype, reader_name(self.encoder))
            ]
            noise = torch.randn(n, c.noise_dim, generator=self.generator, dtype=c.dtype)
            if n < c.batch_size:  # a subset of the envs replans: pad to the compiled batch
                pad = c.batch_size - n
                tensors = [torch.cat([t, t[:1].expand(pad, *t.shape[1:])]) for t in tensors]
                noise = torch.cat([noise, noise.new_zeros(pad, c.noise_dim)])
            chunk = c(*tensors, noise)[:n]
            self._queue.fill(need, chunk[:, : self.n_act].double().numpy())
        return self._queue.pop(ok)

    def _sample_compiled(self, feature: torch.Tensor) -> torch.Tensor:
        c, n = self.compiled, feature.shape[0]
        noise = torch.randn(n, c.noise_dim, generator=self.generator, dtype=feature.dtype)
        if n < c.batch_size:  # a subset of the envs replans: pad to the compiled batch
            pad = c.batch_size - n
            feature = torch.cat([feature, feature.new_zeros(pad, feature.shape[1])])
            noise = torch.cat([noise, noise.new_zeros(pad, c.noise_dim)])
        return c(feature, noise)[:n]

    def _dtype(self) -> torch.dtype:
        p = next(iter(self.decoder.parameters()), None)
        return torch.float32 if p is None else p.dtype

    def export_onnx(self, path: str | os.PathLike) -> Path:
        """Write this policy (corner encoder + unrolled sampler + codec, the noise an input)
        as one ONNX graph for `OnnxPolicy`; see `diffhead.adapters.deploy`. Needs the
        `deploy` extra (ImportError naming `pip install 'diffhead[deploy]'` otherwise). A residual
        policy's law is not in the graph: the file records it and `OnnxPolicy` adds it."""
        return export_onnx(self, path)

    # ---- training ---------------------------------------------------------------------------
    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Imitation loss on a batch of observation tensors plus "expert" twists (B, H, 6)."""
        if "expert" not in batch:
            raise KeyError("the batch needs 'expert' twist chunks (B, H, 6)")
        if len(batch["expert"]) == 0:  # every decoder's mean over B would be a silent NaN
            raise ValueError("a loss needs a batch of at least one sample, got an empty batch")
        feature, _ = self.encoder(batch, None)
        target = batch["expert"] / self.encoder.twist_scale(batch)[:, None, :]
        return self.decoder.loss(feature, target.to(feature.dtype))

    # ---- a user's network -------------------------------------------------------------------
    @classmethod
    def from_net(
        cls,
        net: nn.Module,
        inputs: dict[str, str] | None = None,
        *,
        decoder: str = "decoder",
        n_obs: int = 1,
        n_points: int = 4,
        twist_scale: list[float] | None = None,
        can_act: str = "all",
        n_act: int | None = None,
        board: dict | None = None,
        seed: int = 0,
        meta: dict | None = None,
        residual: str | None = None,
    ) -> ServoPolicy:
        """A user's servo network as a policy: `reset`, `act`, `loss`, `save`, `compile`,
        `export_onnx`, and `diffhead.train.train(policy, config)` to train it.

        `net` is any nn.Module whose `forward` reads `ServoObs` fields by name (`current`
        (B, T, N, 2), `desired` (B, N, 2), `valid` (B, N) bool, `pose` (B, 4, 4),
        `points_star` (B, N, 3), `distance` (B,) metres: `adapters.net.NET_FIELDS`) and
        returns `net.<decoder>(feature)` for one feature (B, F). The decoder is what
        `retrofit(net)` installed (a diffusion head), or the net's own regression decoder
        (feature -> twist (B, 6)), which is wrapped in place in a `ModuleDecoder` (MSE on
        twists; its module stays `net.<decoder>.module`).
        The policy samples the decoder on the feature the net computed (`adapters.net`).

        Args:
            inputs: forward parameter -> field, for parameters not named after a field
                (`{"goal": "desired"}`); parameters with defaults are passed only if mapped.
            decoder: the attribute holding the decoder.
            n_obs, n_points: T and N of the observations the net reads (defaults: the
                current frame, one tag's 4 corners).
            twist_scale: None (twists in m/s, rad/s) or 6 numbers the decoder's twists are
                in units of.
            can_act: "all" (default: every corner detected) or "any" (at least one); an env
                that cannot act gets a zero twist.
            n_act, board, seed, meta, residual: as `ServoPolicy`.

        Raises NetError (a ValueError) listing everything that stops the net from being a
        policy: no decoder at `net.<decoder>`, forward parameters that match no field, a
        decoder called other than once, a feature of another width, an output computed from
        the decoder's instead of returned, buffers changed by an eval forward. The probe that
        finds them runs one eval forward on a made-up observation; nothing of the net is
        changed when it raises. The policy (and so `net`) is returned in eval mode, as a loaded
        one: `diffhead.train.train` switches it to train mode for its updates only.
        """
        from .net import NetEncoder, NetError, _listing, map_inputs, probe_problems, wrap_decoder

        if not isinstance(net, nn.Module):
            raise TypeError(f"from_net needs an nn.Module, got {type(net).__name__}")
        mapping, problems = map_inputs(net, inputs)
        original = getattr(net, decoder, None)
        wrapped, more = wrap_decoder(net, decoder)
        problems += more
        if problems:
            raise NetError(_listing(net, problems))
        setattr(net, decoder, wrapped)
        try:  # any error below (a bad argument, a probe problem) puts the decoder back
            encoder = NetEncoder(
                net,
                decoder,
                mapping,
                n_obs=n_obs,
                n_points=n_points,
                twist_scale=twist_scale,
                can_act=can_act,
            )
            problems += probe_problems(encoder)
            if problems:
                raise NetError(_listing(net, problems))
            policy = cls(
                encoder, wrapped, n_act=n_act, board=board, seed=seed, meta=meta, residual=residual
            )
        except BaseException:
            setattr(net, decoder, original)
            raise
        return policy.eval()

    # ---- checkpoints ------------------------------------------------------------------------
    def config(self) -> dict:
        cfg = {
            "format": CHECKPOINT_FORMAT,
            "encoder": self.encoder.config(),
            "decoder": self.decoder.config(),
            "n_act": self.n_act,
            "board": self.board,
            "seed": self.seed,
            "meta": self.meta,
        }
        if self.residual is not None:
            cfg["residual"] = self.residual
        if self.deploy_settings():
            cfg["deploy"] = self.deploy_settings()
        if self.card is not None:
            cfg["card"] = dict(self.card)
        return cfg

    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write <stem>.safetensors (weights) and <stem>.json (config, plus "weights_sha256",
        the weights file's SHA-256); see `load`."""
        return save_checkpoint(path, self.state_dict(), self.config())

    @classmethod
    def from_config(cls, cfg: dict) -> ServoPolicy:
        """The policy of a `config()` dict, as strict in every section: unknown or missing
        keys are refused at the top level as in the encoder, decoder and head sections, and
        every size is checked before any weight is allocated (ValueError naming the field)."""
        if not isinstance(cfg, dict) or cfg.get("format") != CHECKPOINT_FORMAT:
            got = cfg.get("format") if isinstance(cfg, dict) else type(cfg).__name__
            raise ValueError(f"not a policy config ({CHECKPOINT_FORMAT}): {got!r}")
        check_keys(cfg, "policy config", _REQUIRED, _OPTIONAL)
        check_size("n_act", cfg["n_act"], 1, MAX_HORIZON)
        seed = check_size("seed", cfg.get("seed", 0), -(2**63), 2**64 - 1)  # torch's range
        for key in ("board", "meta"):
            if not isinstance(cfg.get(key), (dict, type(None))):
                raise ValueError(f"{key} must be a JSON object or null, got {cfg[key]!r}")
        policy = cls(
            ENCODERS.build(cfg["encoder"]),
            DECODERS.build(cfg["decoder"]),
            n_act=cfg["n_act"],
            board=cfg.get("board"),
            seed=seed,
            meta=cfg.get("meta"),
            residual=cfg.get("residual"),
        )
        policy.restore_settings(cfg)
        return policy

    def restore_settings(self, cfg: dict) -> None:
        """The deployment settings and the card of a checkpoint config, set on this policy."""
        self.apply_deploy_settings(cfg.get("deploy") or {})
        card = cfg.get("card")
        if card is not None:
            check_keys(card, "card", CARD_KEYS)
            if not all(isinstance(v, str) for v in card.values()):
                raise ValueError(f"a card's entries must be strings, got {card!r}")
            self.card = dict(card)

    @classmethod
    def load(
        cls,
        name_or_path: str | os.PathLike,
        *,
        n_act: int | None = None,
        net: nn.Module | None = None,
        samples: int | None = None,
        safety: str | None = _KEEP,
        corner_filter: dict | None = _KEEP,
    ) -> ServoPolicy:
        """Load a checkpoint by path, or a shipped one by name (`diffhead.models()`;
        "default" is `diffhead.cards.DEFAULT_POLICY`, the one to use for a real camera).

        The policy acts as it was measured: the checkpoint carries its deployment settings
        (draws averaged per plan, sampler overrides, the safety filter, n_act, the residual
        law: `deploy_settings`) and its card (`policy.card`). The overrides:
        n_act: twists executed per plan, in place of the checkpoint's (1 .. its horizon).
        samples: draws averaged per plan (`decoder.samples`), in place of the checkpoint's.
        safety: the safety filter (`ServoPolicy.safety`: None or "visibility"), in place of
            the checkpoint's.
        corner_filter: the corner filter (`ServoPolicy.corner_filter`: None or its settings),
            in place of the checkpoint's.
        net: for a checkpoint of a user's network (`from_net`), a fresh instance of it, into
            which the weights are loaded (no code is ever imported or unpickled from a file):
            `ServoPolicy.load("run/policy", net=MyNet(...))`. Its decoder may be its own
            regression decoder: it is retrofitted (or wrapped) as the saved policy's was, from
            the saved decoder config. The file records the class name (a label, compared
            with a warning only), the input mapping and the layout of the weights; any key,
            dtype or shape that differs is refused with the list of them and both class names,
            and the net is left as it was.

        A bare name (a str with no path separator, e.g. "regression") that names a shipped
        checkpoint always loads the shipped one, so a stray `./regression.json` in the current
        folder cannot shadow it; to load that file, give a path ("./regression",
        `Path("regression")` or "regression.json"). Anything else is a path.
        Weights must match the rebuilt network exactly (no missing, extra or reshaped keys).
        A bad file (unreadable, a config with unknown or missing keys, a wrong type, a size
        past the bounds of `diffhead._checks`, mismatched weights) is a ValueError whose
        message starts with the file's path; nothing is allocated before the sizes are checked.
        The weights are checked against the SHA-256 `save` records in the JSON
        ("weights_sha256") and inside the weights file: a damaged file is a ValueError naming
        it; a checkpoint saved before those checksums (no such key) still loads, unchecked.
        """
        if n_act is not None:  # the caller's argument, refused before any file is read
            check_size("n_act", n_act, 1, MAX_HORIZON)
        if name_or_path == "default":
            from diffhead.cards import DEFAULT_POLICY

            name_or_path = DEFAULT_POLICY
        shipped_name = _shipped_name(name_or_path)
        if shipped_name is not None:
            folder = resources.files("diffhead") / "checkpoints"
            name_or_path = Path(str(folder / shipped_name))
        else:
            weights, _ = checkpoint_paths(name_or_path)
            if not weights.is_file():
                shipped = shipped_checkpoints()
                raise FileNotFoundError(
                    f"no checkpoint at {weights} and no shipped checkpoint named "
                    f"{str(name_or_path)!r}; shipped: {', '.join(shipped) or 'none'}"
                )
        tensors, cfg, source = read_checkpoint(name_or_path)
        if n_act is not None:  # the file's horizon bounds it further, in from_config
            cfg = {**cfg, "n_act": n_act}
        with naming_file(source):  # every error of a bad file names the file
            if net is not None or _encoder_type(cfg) == "net":  # samples set inside its checks
                policy = _load_net(cls, cfg, tensors, net, samples)
            else:
                policy = cls.from_config(cfg)
                with naming_file(checkpoint_paths(name_or_path)[0]):
                    load_state_dict_strict(policy, tensors)
                if samples is not None:
                    set_samples(policy.decoder, samples)
        policy.name = Path(str(name_or_path)).name  # for repr and reports; not saved
        if safety is not _KEEP:
            policy.safety = safety
        if corner_filter is not _KEEP:
            policy.corner_filter = corner_filter
        return policy.eval()


_NET_KEYS = ("type", "class", "attr", "inputs", "n_obs", "n_points", "twist_scale", "can_act")


def _from_saved_net(cls, saved: object, net: nn.Module, *args, **kwargs) -> ServoPolicy:
    """`from_net` for a checkpoint: its errors say which class the weights were saved from."""
    from .net import NetError

    try:
        return cls.from_net(net, *args, **kwargs)
    except NetError as err:
        raise NetError(f"the checkpoint (saved from class {saved!r}) does not fit: {err}") from None


def _encoder_type(cfg: object) -> object:
    encoder = cfg.get("encoder") if isinstance(cfg, dict) else None
    return encoder.get("type") if isinstance(encoder, dict) else None


def _load_net(
    cls, cfg: dict, tensors: dict, net: nn.Module | None, samples: int | None = None
) -> ServoPolicy:
    """`ServoPolicy.load(path, net=net)` for a checkpoint of a user's network (`from_net`);
    `samples` (None: the checkpoint's) is set among the checks, before any weight is copied."""
    from .net import NetError, keys_sha256

    if not isinstance(cfg, dict) or cfg.get("format") != CHECKPOINT_FORMAT:
        got = cfg.get("format") if isinstance(cfg, dict) else type(cfg).__name__
        raise ValueError(f"not a policy config ({CHECKPOINT_FORMAT}): {got!r}")
    check_keys(cfg, "policy config", _REQUIRED, _OPTIONAL)
    enc = cfg["encoder"]
    if _encoder_type(cfg) != "net":
        raise ValueError(
            f"this checkpoint is a built-in policy (encoder {_encoder_type(cfg)!r}), not a "
            "user's network: load it without net="
        )
    saved = enc.get("class") if isinstance(enc, dict) else None
    if net is None:
        raise ValueError(
            f"this checkpoint holds a user's network (class {saved!r}); diffhead never imports "
            f"code from a file: pass a fresh instance, ServoPolicy.load(path, net={saved}(...))"
        )
    if not isinstance(net, nn.Module):
        raise TypeError(f"net must be an nn.Module, got {type(net).__name__}")
    check_keys(enc, "net encoder config", _NET_KEYS, ("keys_sha256",))
    attr, dec_cfg = enc["attr"], cfg["decoder"]
    original = getattr(net, attr, None)
    # the net as it was given, put back on any failure: its decoder, weights and modes
    weights = {k: v.detach().clone() for k, v in net.state_dict().items()}
    modes = {m: m.training for m in net.modules()}
    try:
        if not isinstance(dec_cfg, dict) or dec_cfg.get("type") == "module":
            decoder = original  # the net's own regression decoder, wrapped by from_net
        elif isinstance(original, nn.Module) and original.__class__ is DECODERS[dec_cfg["type"]]:
            decoder = original
        else:  # retrofit it as the saved policy was, from the saved config
            decoder = DECODERS.build(dec_cfg)
            param = (
                next(iter(original.parameters()), None) if isinstance(original, nn.Module) else None
            )
            if param is not None:
                decoder.to(device=param.device, dtype=param.dtype)
            setattr(net, attr, decoder)
        policy = _from_saved_net(
            cls,
            saved,
            net,
            enc["inputs"],
            decoder=attr,
            n_obs=enc["n_obs"],
            n_points=enc["n_points"],
            twist_scale=enc["twist_scale"],
            can_act=enc["can_act"],
            n_act=check_size("n_act", cfg["n_act"], 1, MAX_HORIZON),
            board=cfg.get("board"),
            seed=check_size("seed", cfg.get("seed", 0), -(2**63), 2**64 - 1),
            meta=cfg.get("meta"),
            residual=cfg.get("residual"),
        )
        policy.restore_settings(cfg)
        if samples is not None:
            set_samples(policy.decoder, samples)
        if policy.decoder.config() != dec_cfg:
            raise ValueError(
                f"net.{attr} is configured as {policy.decoder.config()}, the checkpoint's "
                f"decoder as {dec_cfg}"
            )
        try:  # keys, shapes and dtypes, all before any weight is copied
            check_state_dict(policy, tensors, dtypes=True)
        except ValueError as err:
            raise NetError(
                f"the weights do not fit {type(net).__name__} (saved from class {saved!r}): {err}"
            ) from None
        if saved == type(net).__name__ and enc.get("keys_sha256") not in (None, keys_sha256(net)):
            raise NetError(
                f"the layout hash (keys_sha256) recorded in the checkpoint is not that of "
                f"{type(net).__name__}, although every key, dtype and shape matches: the "
                "recorded hash was altered"
            )
        policy.load_state_dict(tensors, strict=True)  # checked above: copies as saved
    except BaseException:
        setattr(net, attr, original)  # the net as it was given
        net.load_state_dict(weights)
        for module, mode in modes.items():
            module.training = mode
        raise
    if saved != type(net).__name__:
        warnings.warn(
            f"loading weights saved from class {saved!r} into {type(net).__name__}: every "
            "key, dtype and shape matches",
            stacklevel=3,
        )
    return policy


def _shipped_name(name_or_path: str | os.PathLike) -> str | None:
    """The shipped checkpoint `ServoPolicy.load(name_or_path)` means, or None for a path.

    Only a plain str without a path separator can name a shipped checkpoint: a Path object
    or a string such as "./regression" is the caller saying "this file".
    """
    if not isinstance(name_or_path, str):
        return None
    if any(sep and sep in name_or_path for sep in ("/", os.sep, os.altsep)):
        return None
    return name_or_path if name_or_path in shipped_checkpoints() else None
