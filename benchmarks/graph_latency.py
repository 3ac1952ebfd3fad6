"""Per-step latency of GraphVS and GraphDiffVS at batch 1, one thread (paper Table IV).

Parts, each timed separately on the same Set-A observation of the 2x2 board (16 corners),
with the GRU memory carried as in a servo loop (the graph is built once per target):
  encoder   `GraphVSEncoder.encode` (point -> cluster transformer, both images)
  backbone  `GraphVSEncoder.backbone` (PERConv -> graph-conv GRU -> PERConv + attention pool)
  head      GraphVS's decoder (two MLPs) or GraphDiffVS's DiffusionDecoder.sample (flow,
            its default 2 Euler steps from z = 0, `GRAPHDIFFVS_SAMPLING`), both to a (1, 6) twist
Median over `--reps` calls after warm-up, eager PyTorch, untrained weights (latency does not
depend on them). `act_ms`: the whole control step a user calls, `ServoPolicy.act` of the
shipped checkpoints at batch 1 (observation to twist, memory carried), eager and compiled
(`policy.compile()`: the recurrent encoder eager, the decoder a traced plan), the two policies
timed in interleaved rounds.

    .venv/bin/python benchmarks/graph_latency.py   # -> benchmarks/results/graph_latency.json
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch
from _common import median_ms, write_result

from diffhead.adapters import ServoPolicy, graphdiffvs, obs_to_tensors
from diffhead.backbones.graphvs import GraphVS
from diffhead.bench.paper import TABLE_IV_MS
from diffhead.sim import ServoEnv

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks/results/graph_latency.json"
WARMUP = 50  # calls before timing each part


@torch.no_grad()
def measure_net(net: torch.nn.Module, x: dict[str, torch.Tensor], reps: int) -> dict:
    """Median ms of encoder, backbone, head (and their sum, and one full forward)."""
    enc, dec = net.encoder, net.decoder
    _, state = enc(x, None)  # the graph of this target, built once
    f, pos, seen, state = enc.encode(x, state)
    feature, _ = enc.backbone(f, pos, seen, state)
    head = dec.sample if hasattr(dec, "sample") else dec
    parts = {
        "encoder": median_ms(lambda: enc.encode(x, state), reps, WARMUP),
        "backbone": median_ms(lambda: enc.backbone(f, pos, seen, state), reps, WARMUP),
        "head": median_ms(lambda: head(feature), reps, WARMUP),
    }
    parts["total"] = sum(parts.values())
    parts["full_step"] = median_ms(lambda: net(x, state), reps, WARMUP)
    return {"ms": parts, "params": sum(p.numel() for p in net.parameters())}


def measure(reps: int, seed: int) -> dict:
    torch.manual_seed(seed)
    x = obs_to_tensors(ServoEnv(1, "A", board="grid2x2", seed=seed).reset())
    diff = graphdiffvs().eval()
    out = {
        "graphvs": measure_net(GraphVS().eval(), x, reps),
        "graphdiffvs": measure_net(diff, x, reps),
    }
    out["graphdiffvs"]["head_steps"] = diff.decoder.head.config.steps
    out["graphdiffvs"]["head_temperature"] = diff.decoder.head.config.temperature
    return out


ROUNDS = 5
"""Interleaved rounds of the act() timing (each policy and path once per round; the median of
each's round medians), so a slow spell of the machine hits every path alike."""


def measure_act(reps: int, seed: int) -> dict:
    """Median ms of one ServoPolicy.act at batch 1 per shipped graph policy, eager and
    compiled, and GraphDiffVS's over GraphVS's per path."""
    obs = ServoEnv(1, "A", board="grid2x2", seed=seed).reset()
    policies = {}
    for name in ("graphvs", "graphdiffvs"):
        for path in ("eager", "compiled"):
            policy = ServoPolicy.load(name).eval()
            if path == "compiled":
                policy.compile(batch_size=1)
            policy.reset()
            policies[name, path] = policy
    rounds: dict = {key: [] for key in policies}
    for _ in range(ROUNDS):
        for key, policy in policies.items():
            rounds[key].append(median_ms(lambda p=policy: p.act(obs), reps // ROUNDS, WARMUP))
    ms = {f"{n}/{p}": statistics.median(v) for (n, p), v in rounds.items()}
    ratio = {p: ms[f"graphdiffvs/{p}"] / ms[f"graphvs/{p}"] for p in ("eager", "compiled")}
    return {"ms": ms, "graphdiffvs_over_graphvs": ratio, "target_ratio": 1.15}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    result = {
        "batch": 1,
        "threads": 1,
        "board": "grid2x2 (16 corners)",
        "reps": args.reps,
        "torch": torch.__version__,
        "paper_table4_ms": TABLE_IV_MS,
        "target_total_ms_graphdiffvs": 3.0,
        **measure(args.reps, args.seed),
        "act_ms": measure_act(args.reps, args.seed),
    }
    result["graphdiffvs_within_target"] = result["graphdiffvs"]["ms"]["total"] <= 3.0
    for name in ("graphvs", "graphdiffvs"):
        ms = result[name]["ms"]
        print(f"{name:12s} " + "  ".join(f"{k} {v:.3f} ms" for k, v in ms.items()))
    act = result["act_ms"]
    print("act() " + "  ".join(f"{k} {v:.3f} ms" for k, v in act["ms"].items()))
    print(
        "graphdiffvs / graphvs "
        + "  ".join(f"{k} {v:.2f}x" for k, v in act["graphdiffvs_over_graphvs"].items())
    )
    write_result("graph_latency", result, out=args.out)


if __name__ == "__main__":
    main()
