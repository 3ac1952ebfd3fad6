"""Env-steps per second of `ServoEnv` (analytic mode) with the default expert acting.

Each iteration: twist = env.expert(); env.step(twist); reset the done envs. Writes
benchmarks/results/env_throughput.json. Target: >= 100,000 env-steps/s at 4096 envs.
"""

from __future__ import annotations

import time

from _common import write_result

from diffhead.sim import ServoEnv

SIZES = (1, 256, 4096)
SECONDS = 3.0  # timed wall-clock per size, after a warm-up


def measure(num_envs: int, seconds: float = SECONDS, sampling: str = "A") -> dict:
    env = ServoEnv(num_envs, sampling, seed=0)
    env.reset()
    for _ in range(5):  # warm-up
        env.step(env.expert())
    iters, resets = 0, 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, info = env.step(env.expert())
        if info["done"].any():
            resets += int(info["done"].sum())
            env.reset(mask=info["done"])
        iters += 1
    elapsed = time.perf_counter() - t0
    return {
        "num_envs": num_envs,
        "iterations": iters,
        "seconds": elapsed,
        "env_steps_per_s": iters * num_envs / elapsed,
        "ms_per_iteration": 1e3 * elapsed / iters,
        "episode_resets": resets,
    }


def main() -> None:
    rows = [measure(n) for n in SIZES]
    for r in rows:
        print(
            f"{r['num_envs']:5d} envs: {r['env_steps_per_s']:12,.0f} env-steps/s "
            f"({r['ms_per_iteration']:.2f} ms per batched step)"
        )
    write_result(
        "env_throughput",
        {
            "what": "ServoEnv analytic mode, Set A, default Expert acting, done envs reset by mask",
            "target_env_steps_per_s_at_4096": 100_000,
            "results": rows,
        },
    )


if __name__ == "__main__":
    main()
