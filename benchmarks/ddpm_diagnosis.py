"""Why the epsilon-predicting DDPM head servoes worse than the flow head: where its error lies.

On expert-labelled Set-A states (the expert's 8-step chunks encoded by the codec, the targets
both heads were trained on) this measures, for the shipped `diffusionvs-ddpm-eps` (epsilon
prediction, the paper's; cosine schedule, K = 100) against the shipped `diffusionvs` (flow):

* loss by timestep: the epsilon MSE at step k and the clean-action error it implies,
  x0_hat = (a_k - sqrt(1 - ab_k) eps_hat) / sqrt(ab_k), whose error is the epsilon error
  times sqrt((1 - ab_k) / ab_k): large at the noisy end, where DDIM takes its first steps;
* the DDIM-10 chain step by step: the error of x0_hat against the expert action and the share
  of x0_hat entries the sampler clips to [-1, 1];
* x0_hat's error when each state is given another state's condition: whether the head uses
  its condition at all at that noise level;
* the final action error (MSE in action space, mean angle of the linear and angular twist
  directions) for DDIM 10, DDIM started below the last, almost pure-noise step (k = 99,
  alpha_bar ~ 2e-7), the ancestral DDPM 100, DDIM without the per-step clip, and flow 4.

And, as a check of the fix, the same DDPM head trained with clean-action prediction
(`prediction="data"`) against epsilon and flow on a small deterministic conditional map
(a = tanh(W c), c ~ N(0, I_16), 8-D action, width 128, depth 2, AdamW 1e-3, batch 256):
the action error of each sampler after the same number of steps.

    python benchmarks/ddpm_diagnosis.py [--envs 512] [--toy-iters 3000]
    # -> results/ddpm_diagnosis.json
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from _common import write_result

from diffhead import DiffusionHead
from diffhead.adapters import ServoPolicy, obs_to_tensors
from diffhead.sim import ServoEnv


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    cos = torch.nn.functional.cosine_similarity(a, b, dim=-1).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos)).mean())


def twist_errors(twist: torch.Tensor, expert: torch.Tensor) -> dict[str, float]:
    return {
        "v_angle_deg": angle_deg(twist[..., :3], expert[..., :3]),
        "w_angle_deg": angle_deg(twist[..., 3:], expert[..., 3:]),
        "v_norm_rel_err": float(
            (
                (twist[..., :3].norm(dim=-1) - expert[..., :3].norm(dim=-1)).abs()
                / expert[..., :3].norm(dim=-1).clamp_min(1e-4)
            ).median()
        ),
    }


def toy(iters: int, seed: int) -> dict[str, float]:
    """Action MSE of DDIM 10 (epsilon / data prediction) and flow 4 on a = tanh(W c)."""
    gen = torch.Generator().manual_seed(seed)
    W = torch.randn(16, 8, generator=gen) / 2
    test_c = torch.randn(2000, 16, generator=gen)
    arms = {
        "ddpm-epsilon/ddim10": ("ddpm", None),
        "ddpm-data/ddim10": ("ddpm", "data"),
        "flow-data/euler4": ("flow", "data"),
    }
    out = {}
    for label, (objective, prediction) in arms.items():
        torch.manual_seed(seed)
        head = DiffusionHead(
            16, 8, 1, objective=objective, prediction=prediction, width=128, depth=2
        )
        opt = torch.optim.AdamW(head.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(seed + 1)
        for _ in range(iters):
            c = torch.randn(256, 16, generator=g)
            loss = head.loss(c, torch.tanh(c @ W).unsqueeze(1), generator=g)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        sample = head.sample(test_c, generator=torch.Generator().manual_seed(seed + 2))
        out[label] = float(((sample[:, 0] - torch.tanh(test_c @ W)) ** 2).mean())
        print(label, out[label], flush=True)
    return out


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--envs", type=int, default=512)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--toy-iters", type=int, default=3000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = ServoEnv(args.envs, "A", seed=args.seed)
    obs = env.reset()
    rng = np.random.default_rng(args.seed)
    stop = rng.integers(0, 40, args.envs)
    for k in range(40):  # states along the expert's path, 0-39 steps in
        twist = env.expert()
        twist[stop <= k] = 0.0
        obs, _ = env.step(twist)
    expert = torch.as_tensor(env.expert_chunk(8), dtype=torch.float32)
    x = obs_to_tensors(obs)
    ddpm, flow = ServoPolicy.load("diffusionvs-ddpm-eps"), ServoPolicy.load("diffusionvs")
    feature = ddpm.encoder(x, None)[0]
    head, codec = ddpm.decoder.head, ddpm.decoder.codec
    x0 = codec.encode(expert).flatten(1)  # (n, 64) the training target
    sched, K = head.schedule, head.config.num_train_steps
    gen = torch.Generator().manual_seed(args.seed)
    shuffle = torch.randperm(x0.shape[0], generator=gen)  # each state gets another's condition

    by_k = []
    for k in (0, 10, 25, 50, 75, 90, 95, 99):
        eps = torch.randn(x0.shape, generator=gen)
        kk = torch.full((x0.shape[0],), k)
        a = sched.add_noise(x0, eps, kk)
        eps_hat = head.denoiser(a, kk.float() / K, feature)
        ab = float(sched.alpha_bar[k])
        x0_hat = (a - math.sqrt(1 - ab) * eps_hat) / math.sqrt(ab)
        eps_shuffled = head.denoiser(a, kk.float() / K, feature[shuffle])
        x0_shuffled = (a - math.sqrt(1 - ab) * eps_shuffled) / math.sqrt(ab)
        by_k.append(
            {
                "k": k,
                "alpha_bar": ab,
                "eps_mse": float(((eps_hat - eps) ** 2).mean()),
                "x0_mse": float(((x0_hat - x0) ** 2).mean()),
                "x0_mse_other_cond": float(((x0_shuffled - x0) ** 2).mean()),
                "x0_mse_clipped": float(((x0_hat.clamp(-1, 1) - x0) ** 2).mean()),
                "x0_error_gain": math.sqrt((1 - ab) / ab),
            }
        )
        print(by_k[-1])

    coef = sched.ddim_coefficients(10)
    t = torch.tensor(coef.k, dtype=torch.float32) / K
    z0 = torch.randn(x0.shape, generator=gen)
    chain, a = [], z0.clone()
    for i, k in enumerate(coef.k):
        eps_hat = head.denoiser(a, t[i].expand(a.shape[0]), feature)
        raw = coef.A[i] * a - coef.B[i] * eps_hat
        chain.append(
            {
                "step": i,
                "k": k,
                "x0_hat_mse": float(((raw - x0) ** 2).mean()),
                "clipped_share": float((raw.abs() > 1).float().mean()),
            }
        )
        a = coef.P[i] * raw.clamp(-1, 1) + coef.Q[i] * a
        print(chain[-1])

    def unclipped_ddim() -> torch.Tensor:
        a = z0.clone()
        for i in range(len(coef.k)):
            raw = coef.A[i] * a - coef.B[i] * head.denoiser(a, t[i].expand(a.shape[0]), feature)
            a = coef.P[i] * raw + coef.Q[i] * a
        return a.clamp(-1, 1).view(-1, 8, 8)

    def ddim_from(ks: list[int]) -> torch.Tensor:
        """DDIM (eta = 0, x0_hat clipped) over the step indices ks, starting from z0 as a_ks[0]."""
        ab = sched.alpha_bar.double()
        a = z0.clone()
        for i, k in enumerate(ks):
            ab_k = float(ab[k])
            ab_prev = float(ab[ks[i + 1]]) if i + 1 < len(ks) else 1.0
            eps_hat = head.denoiser(a, torch.full((a.shape[0],), k / K), feature)
            x0_hat = ((a - math.sqrt(1 - ab_k) * eps_hat) / math.sqrt(ab_k)).clamp(-1, 1)
            eps_re = (a - math.sqrt(ab_k) * x0_hat) / math.sqrt(1 - ab_k)
            a = math.sqrt(ab_prev) * x0_hat + math.sqrt(1 - ab_prev) * eps_re
        return a.clamp(-1, 1).view(-1, 8, 8)

    finals = {
        "ddim10": head.denoise(feature, z0.clone(), "ddim", 10),
        "ddim9_from_k89": ddim_from(list(range(89, -1, -10))),
        "ddim10_from_k94": ddim_from([94, *range(89, -1, -10)]),
        "ddim10_no_step_clip": unclipped_ddim(),
        "ddpm100": head.draw(feature, "ddpm", 100, 1.0, generator=gen),
        "flow4": flow.decoder.head.denoise(flow.encoder(x, None)[0], z0.clone(), "euler", 4),
    }
    final = {}
    for name, action in finals.items():
        final[name] = {
            "action_mse": float(((action.flatten(1) - x0) ** 2).mean()),
            **twist_errors(codec.decode(action), expert),
        }
        print(name, final[name])
    with torch.enable_grad():
        fix = toy(args.toy_iters, args.seed)
    payload = {
        "envs": args.envs,
        "seed": args.seed,
        "loss_by_k": by_k,
        "ddim10_chain": chain,
        "final": final,
        "toy_iters": args.toy_iters,
        "toy_action_mse": fix,
    }
    write_result("ddpm_diagnosis", payload)


if __name__ == "__main__":
    main()
