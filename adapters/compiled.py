"""The sample-and-decode step of a policy as one fixed graph, and its compiled form.

`PlanGraph` is what a decoder does per plan, with the sampler loop unrolled for the configured
steps and the initial noise an input:

    feature (B, F), noise (B, H*D) ~ N(0, I)  ->  twist chunk (B, H, 6)

so the same function can be traced (`ServoPolicy.compile`) or exported (`export_onnx`), and a
run is reproducible from its noise. The eager path draws that noise from the same generator in
the same order, so eager, compiled and exported policies give the same twists for the same seed.
At batch 1 the eager cost is per-op Python overhead rather than arithmetic, which tracing and
freezing remove.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from diffhead.heads import DiffusionHead
from diffhead.samplers import SAMPLERS

from .decoders import HeadDecoder

BACKENDS = ("jit", "aoti")


class PlanGraph(nn.Module):
    """feature (B, F), noise (B, noise_dim) -> twist chunk (B, H, 6) for a fixed sampling plan.

    Wraps any decoder of `ServoPolicy`: a HeadDecoder runs its head's sampler (`plan` =
    `head.resolve(**decoder.sampling)` at build time) from `noise` scaled by the temperature and
    decodes with its codec; a regression head or any other decoder (e.g. GraphVSDecoder) is
    deterministic, has noise_dim 0 and ignores `noise`. A sampler that draws noise at every step
    (DDPM ancestral) has no fixed graph and is refused.
    """

    def __init__(self, decoder: nn.Module) -> None:
        super().__init__()
        self.decoder = decoder
        self.plan: tuple = ()
        self.noise_dim = 0
        if isinstance(decoder, HeadDecoder):
            self.plan = decoder.head.resolve(**decoder.sampling)
            if isinstance(decoder.head, DiffusionHead):
                sampler = self.plan[0]
                if SAMPLERS[sampler].stochastic:
                    raise ValueError(
                        f"sampler {sampler!r} draws noise at every step and has no fixed graph; "
                        "compile or export a deterministic sampler (set decoder.sampling)"
                    )
                cfg = decoder.head.config
                self.noise_dim = cfg.horizon * cfg.action_dim

    def forward(self, feature: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        dec = self.decoder
        if not isinstance(dec, HeadDecoder):
            out = dec(feature)
            return out if out.dim() == 3 else out.unsqueeze(1)
        if self.noise_dim == 0:
            return dec.codec.decode_tensor(dec.head.draw(feature))
        sampler, steps, temperature = self.plan
        z = noise if temperature == 1.0 else noise * temperature
        return dec.codec.decode_tensor(dec.head.denoise(feature, z, sampler, steps))


@dataclass
class CompiledPlan:
    """A traced PlanGraph for one batch size and dtype (held by a ServoPolicy, not a module of
    it, so it never enters the state dict).

    Attributes:
        graph: the compiled callable (feature, noise) -> chunk (batch_size, H, 6).
        backend: how it was compiled: "jit" (torch.jit.trace, freeze, optimize) or "aoti"
            (AOTInductor with freezing and max-autotune; the backend asked for may differ,
            see `compile_plan`).
        batch_size, dtype: the only input batch size and dtype it accepts.
        plan: the decoder's (sampler, steps, temperature) it was built for.
        noise_dim: width of the noise input (0: deterministic decoder).
        feature_dim: F.
    """

    graph: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    backend: str
    batch_size: int
    dtype: torch.dtype
    plan: tuple
    noise_dim: int
    feature_dim: int

    def __call__(self, feature: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.graph(feature, noise)


def compile_plan(
    decoder: nn.Module, feature_dim: int, batch_size: int, dtype: torch.dtype, backend: str = "jit"
) -> CompiledPlan:
    """Compile the decoder's PlanGraph for inputs of exactly (batch_size, dtype).

    "jit": torch.jit.trace + freeze + optimize_for_inference (about a second). "aoti":
    torch.export + AOTInductor with freezing and max-autotune, compiled to a shared library by
    the C++ compiler (minutes; the artefact is tied to this CPU); without a C++ compiler ($CXX
    or g++ on PATH) it warns and uses "jit" (`CompiledPlan.backend` says which ran). Either
    way the weights are frozen in: compile again after training.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown compile backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    graph = PlanGraph(decoder).eval()
    feature = torch.zeros(batch_size, feature_dim, dtype=dtype)
    noise = torch.zeros(batch_size, graph.noise_dim, dtype=dtype)
    compiler = os.environ.get("CXX", "g++")
    if backend == "aoti" and shutil.which(compiler) is None:
        warnings.warn(
            f"no C++ compiler ({compiler!r} not on PATH) for AOTInductor: compiling "
            "with the jit backend instead",
            stacklevel=2,
        )
        backend = "jit"
    with torch.no_grad():
        graph(feature, noise)  # fills the schedule and codec caches outside the trace
        compiled = (
            _aoti(graph, feature, noise) if backend == "aoti" else _jit(graph, feature, noise)
        )
    return CompiledPlan(
        compiled, backend, batch_size, dtype, graph.plan, graph.noise_dim, feature_dim
    )


def _jit(graph: PlanGraph, feature: torch.Tensor, noise: torch.Tensor):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit.freeze: still the fast path
        frozen = torch.jit.freeze(torch.jit.trace(graph, (feature, noise)))
        return torch.jit.optimize_for_inference(frozen)


def _aoti(graph: PlanGraph, feature: torch.Tensor, noise: torch.Tensor):
    program = torch.export.export(graph, (feature, noise))
    folder = tempfile.mkdtemp(prefix="diffhead-aoti-")
    package = torch._inductor.aoti_compile_and_package(
        program,
        package_path=os.path.join(folder, "plan.pt2"),
        inductor_configs={"freezing": True, "max_autotune": True},
    )
    return torch._inductor.aoti_load_package(package)
