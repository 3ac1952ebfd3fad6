"""The training presets of the shipped checkpoints (`diffhead train --preset NAME`).

All share one budget (frames, updates, envs, network size) so that Table I compares the heads
and the inputs at an equal training budget; only the head, the input and the observation model
change. The shipped `diffusionvs`, `regression`, `diffusionvs-pose` and `regression-pose`
are trained in two stages, the same for every pair: the `-exact` preset, then `NOISE_AWARE`
fine-tuning from it.
"""

from __future__ import annotations

from .config import TrainConfig

__all__ = [
    "NOISE_AWARE",
    "NOT_SHIPPED",
    "PNP_SHORTCUT",
    "PRESETS",
    "preset",
]

_BASE = TrainConfig(
    objective="flow", frames=600_000, num_envs=128, frames_per_update=32, eval_every=100_000
)

PRESETS: dict[str, TrainConfig] = {
    "diffusionvs-exact": _BASE,
    "diffusionvs-ddpm": _BASE.replace(objective="ddpm", prediction="data"),
    "diffusionvs-ddpm-eps": _BASE.replace(objective="ddpm"),
    "regression-exact": _BASE.replace(head="regression"),
    "diffusionvs-pose-exact": _BASE.replace(with_pose=True),
    "regression-pose-exact": _BASE.replace(head="regression", with_pose=True),
}
"""Stage 1: noise-free training on exact corners, a receding horizon of n_act = 4. The DDPM arm
predicts the clean action (`prediction="data"`); `diffusionvs-ddpm-eps` is the paper's epsilon
prediction, which does not servo (docs/results.md, benchmarks/ddpm_diagnosis.py)."""

NOISE_AWARE = _BASE.replace(frames=400_000, observation="detector", n_act=1)
"""Stage 2 of the shipped policies: fine-tune a stage-1 checkpoint acting on the calibrated
`detector` observations (the goal corners too), labels from the true state, replanning every
control step (n_act = 1): executing several actions of a chunk open-loop acts on one noisy
frame for several steps."""

PRESETS.update(
    {
        "diffusionvs": NOISE_AWARE.replace(init="diffusionvs-exact"),
        "regression": NOISE_AWARE.replace(head="regression", init="regression-exact"),
        "diffusionvs-pose": NOISE_AWARE.replace(with_pose=True, init="diffusionvs-pose-exact"),
        "regression-pose": NOISE_AWARE.replace(
            head="regression", with_pose=True, init="regression-pose-exact"
        ),
        "diffusionvs-abc": NOISE_AWARE.replace(
            sampling="ABC", frames=1_000_000, init="diffusionvs-exact"
        ),
        "regression-abc": NOISE_AWARE.replace(
            head="regression", sampling="ABC", frames=1_000_000, init="regression-exact"
        ),
    }
)
"""The `-abc` pair is stage 2 on Sets A, B and C mixed (a third of the envs each), for Sets B
and C, which Set-A training does not carry over to; 1M frames, since its validation success was
still rising at the end of a 600k-frame run. An `-abc` checkpoint ships only if it beats the
Set-A policy of its head on both B and C (validation seed 1, `detector`); `regression-abc` did
not, so its preset is kept to reproduce the comparison but it is not shipped (docs/results.md)."""

PRESETS["diffusionvs-shortcut"] = NOISE_AWARE.replace(objective="shortcut", frames=1_000_000)
"""The few-step arm: a shortcut head (1, 2, 4, ... sampling steps from one checkpoint), trained
in one stage on `detector` observations for the budget of both stages of `diffusionvs` (a
shortcut denoiser also reads the step size, so it cannot start from a flow checkpoint). It
ships if it reaches 90 % at its default 2 steps on 200 validation episodes (seed 1, `detector`)."""

PRESETS["diffusionvs-shortcut-abc"] = PRESETS["diffusionvs-shortcut"].replace(
    sampling="ABC", init="diffusionvs-shortcut"
)
"""The shortcut head fine-tuned on Sets A, B and C mixed (1M frames from `diffusionvs-shortcut`),
under the `-abc` shipping rule against `diffusionvs-shortcut`."""


PRESETS.update(
    {
        f"{head}-pnp-abc": PRESETS[f"{head}-pose"].replace(
            estimate_pose=True, sampling="ABC", frames=1_000_000, init=f"{head}-pose"
        )
        for head in ("diffusionvs", "regression")
    }
)
"""Corner policies that read the pose the way `pnp-pbvs` does: PnP on the observed corners of
both views (`estimate_pose`), on Sets A, B and C mixed, fine-tuned for 1M frames from the
true-pose policy of their head (`-pose`). For Sets B and C, where the corner-only policies stall
with a small tag while the true-pose ones do not. Each ships if it beats `diffusionvs-abc` on
both B and C (validation seed 1, `detector`)."""


PNP_SHORTCUT = NOISE_AWARE.replace(
    objective="shortcut",
    with_pose=True,
    estimate_pose=True,
    with_pose_error=True,
    rotation_error="sin",
    sampling="ABC",
    frames=1_500_000,
)
"""The PnP pose with its error decoupled into direction and log-magnitude features
(`with_pose_error`), a shortcut head, one 1.5M-frame stage on Sets A, B and C under `detector`
(the input width differs from the `-pose` checkpoints', so it cannot start from them). Its
rotation error is the sine of the angle, the option's first form (`CornerEncoder`)."""
PRESETS["diffusionvs-shortcut-pnp-abc"] = PNP_SHORTCUT
PRESETS["diffusionvs-shortcut-pnp-abc-raw"] = PNP_SHORTCUT.replace(with_pose_error=False)
"""`-raw` is the ablation without the pose-error features, same recipe otherwise. The one of the
two that is better on B and C ships if it also beats `diffusionvs-pnp-abc` on both (validation
seed 1, `detector`)."""

PRESETS["diffusionvs-shortcut-pnp-abc-ft"] = PNP_SHORTCUT.replace(
    frames=1_000_000, lr=3e-4, init="diffusionvs-shortcut-pnp-abc"
)
"""`diffusionvs-shortcut-pnp-abc` fine-tuned for 1M more frames at a third of its learning rate
(its validation success had levelled off at the end of the 1.5M-frame stage while the rate was
still decaying). It replaces `diffusionvs-shortcut-pnp-abc` only if it beats it on both B and C on
300 validation episodes per set (seed 1, `detector`)."""

PRESETS["diffusionvs-shortcut-pnp-angle-abc"] = PNP_SHORTCUT.replace(rotation_error="angle")
"""`diffusionvs-shortcut-pnp-abc` with the rotation error's magnitude as the angle rather than
its sine (`CornerEncoder(rotation_error="angle")`), same recipe and budget: the sine folds a
relative rotation above 90 deg onto its supplement, and every tag loss of the sine policy on
300 validation episodes per set (seed 2) started above 90 deg. It replaces
`diffusionvs-shortcut-pnp-abc` only if it beats it on both B and C on 300 validation episodes
per set (seed 1, `detector`)."""

PRESETS["regression-pnp-angle-abc"] = PRESETS["diffusionvs-shortcut-pnp-angle-abc"].replace(
    head="regression", objective="flow"
)
"""The regression head on the same input, recipe and budget as
`diffusionvs-shortcut-pnp-angle-abc` (one 1.5M-frame stage), for Table I under the PnP pose;
`objective` is unused by a regression head. It ships if it beats `regression-pnp-abc` on both
B and C on 300 validation episodes per set (seed 1, `detector`)."""

PRESETS["diffusionvs-shortcut-pnp-angle-wide-abc"] = PRESETS[
    "diffusionvs-shortcut-pnp-angle-abc"
].replace(width=512)
"""`diffusionvs-shortcut-pnp-angle-abc` at width 512 (4x the weights per layer), same frames:
the remaining tag losses of the width-256 policies are near-180 deg starts where the expert's
small image-keeping turn is what the student misses, a precision question in rare states. It
replaces `diffusionvs-shortcut-pnp-abc` only if it beats it on both B and C on 300 validation
episodes per set (seed 1, `detector`)."""

PRESETS["diffusionvs-shortcut-pnp-angle-hist-abc"] = PRESETS[
    "diffusionvs-shortcut-pnp-angle-abc"
].replace(n_obs=2)
"""`diffusionvs-shortcut-pnp-angle-abc` reading the last two frames of corners (`n_obs=2`),
same recipe and budget: a start near 180 deg from the goal is ambiguous in which way to turn,
and a one-frame policy that draws fresh noise each step can change its mind between steps; the
previous frame shows which way the camera is already moving. It replaces
`diffusionvs-shortcut-pnp-abc` only if it beats it on both B and C on 300 validation episodes
per set (seed 1, `detector`)."""

PRESETS["diffusionvs-shortcut-pnp-angle-turns-abc"] = PRESETS[
    "diffusionvs-shortcut-pnp-angle-abc"
].replace(hard_turns=0.25)
"""`diffusionvs-shortcut-pnp-angle-abc` trained with a quarter of its episodes' goals turned
more than 150 deg from the start (`hard_turns=0.25`, about twice the sets' own share of such
starts), same budget: those starts are where the shipped policy still loses the tag, a
precision miss in states it rarely visits. It replaces `diffusionvs-shortcut-pnp-abc` only if
it beats it on both B and C on 300 validation episodes per set (seed 1, `detector`)."""

PRESETS["diffusionvs-shortcut-narrow"] = PRESETS["diffusionvs-shortcut"].replace(width=128)
"""`diffusionvs-shortcut` at width 128, same recipe and budget: at batch 1 a 2-step sample runs
the width-256 trunk twice, about twice the regression policy's one pass, and a width-128 pass
costs a quarter of the multiply-adds. It ships if its
Set-A success under `detector` is at least `diffusionvs-shortcut`'s on 300 validation episodes
(seed 1), and at its 2 sampling steps at least its own at 8 (the issue's 10-step reference; a
shortcut head samples in powers of two)."""

PRESETS["diffusionvs-shortcut-w192"] = PRESETS["diffusionvs-shortcut"].replace(width=192)
"""`diffusionvs-shortcut` at width 192, same recipe and budget. Timed before training (ad hoc,
untrained weights, interleaved, one thread): a width-256 denoiser's weights (seven 256 x 256
layers) do not stay in this CPU's 2 MB L2 cache across the two passes of a 2-step sample, and
a width-192 one's do. It ships if its Set-A success under `detector` is at least
`diffusionvs-shortcut`'s on 300 validation episodes of seed 11, and at its 2 sampling steps at
least its own at 8 on the same episodes (the rule of `diffusionvs-shortcut-narrow`, on a seed
no earlier choice has read)."""

for _h in (2, 4):
    PRESETS[f"diffusionvs-shortcut-pnp-angle-h{_h}-abc"] = PRESETS[
        "diffusionvs-shortcut-pnp-angle-abc"
    ].replace(horizon=_h)
"""`diffusionvs-shortcut-pnp-angle-abc` with a chunk of 2 or 4 twists instead of 8, same budget:
it executes only the first twist of each plan (`n_act=1`), and the far entries of a chunk,
guesses about states a noisy view cannot pin down, take most of the loss. Each replaces
`diffusionvs-shortcut-pnp-abc` only if it beats it on both B and C on 300 validation episodes
per set (seed 1, `detector`); if both do, the one better on C."""

for _suffix, _radius in (("observed", 0.03), ("observed-all", 10.0)):
    PRESETS[f"diffusionvs-shortcut-pnp-abc-{_suffix}"] = PNP_SHORTCUT.replace(
        frames=600_000,
        lr=3e-4,
        init="diffusionvs-shortcut-pnp-abc",
        observed_teacher_radius=_radius,
    )
"""`diffusionvs-shortcut-pnp-abc` fine-tuned for 600k frames at a third of its learning rate with
the observed teacher (`TrainConfig.observed_teacher_radius`): states truly within 3 cm of their
goal (`-observed`), or every state (`-observed-all`, 10 m), are labelled by the expert law on
the PnP estimate of the observed corners, as `pnp-hybrid` acts, instead of the true state. The
B / C setting's misses rest where its own observed error is still a few millimetres, where
`pnp-hybrid` drives it to zero. Each replaces `diffusionvs-shortcut-pnp-abc` in the B / C
setting (`@samples=8@visibility`) only if it beats it there on both B and C on 300 episodes per
set of validation seed 7 (`detector`), a seed no earlier choice read; if both do, the one better
on C."""

PRESETS["diffusionvs-shortcut-pnp-abc-observed-all-long"] = PRESETS[
    "diffusionvs-shortcut-pnp-abc-observed-all"
].replace(frames=1_500_000)
PRESETS["diffusionvs-shortcut-pnp-observed-abc"] = PNP_SHORTCUT.replace(
    observed_teacher_radius=10.0
)
"""The observed teacher on every state, trained longer: `-observed-all-long` fine-tunes the
shipped policy for 1.5M frames instead of 600k, `diffusionvs-shortcut-pnp-observed-abc` is
`diffusionvs-shortcut-pnp-abc`'s own 1.5M-frame recipe from scratch with those labels. On
validation seed 7 `-observed-all` still rested 0.02-0.06 px short of the goal view in its misses,
where `pnp-hybrid` rests at 0.000 px: an imitation of the law not yet precise near the goal. Each
replaces `diffusionvs-shortcut-pnp-abc` in the B / C setting (`@samples=8@visibility`) only if it
beats it there on both B and C on 300 episodes per set of validation seed 8 (`detector`), a seed
no earlier choice read; if both do, the one better on C."""

PRESETS["diffusionvs-shortcut-pnp-residual-abc"] = PRESETS[
    "diffusionvs-shortcut-pnp-abc-observed"
].replace(residual="pnp-hybrid")
"""A residual policy on `pnp-hybrid` (`TrainConfig.residual`): act() adds the law on the PnP
estimate of the observed views to the network's twist, and the network, fine-tuned from
`diffusionvs-shortcut-pnp-abc` for 600k frames at a third of its learning rate, learns the
expert's chunk minus the law's, zero within 3 cm of the goal (the observed teacher). Near the
goal it acts as the law, which holds still where the observed error is zero; the imitated law of
`-observed-all` still wandered there. It replaces `diffusionvs-shortcut-pnp-abc` in the B / C
setting (`@samples=8@visibility`) only if, in that setting, its SR is at least `pnp-hybrid`'s on
both B and C on 300 episodes per set of validation seed 9 (`detector`), a seed no earlier choice
read."""

for _base in ("diffusionvs-shortcut-pnp-angle", "regression-pnp-angle"):
    PRESETS[f"{_base}-residual-abc"] = PRESETS[f"{_base}-abc"].replace(
        frames=600_000,
        lr=3e-4,
        init=f"runs/v04/{_base}-abc/policy",
        observed_teacher_radius=0.03,
        residual="pnp-hybrid",
    )
"""Table I under the residual design: the equal-budget pair `diffusionvs-shortcut-pnp-angle-abc` /
`regression-pnp-angle-abc` (1.5M frames each, not shipped; made first by their presets into
`runs/v04/`), each fine-tuned as `diffusionvs-shortcut-pnp-residual-abc` was (600k frames at a
third of the learning rate, a residual on `pnp-hybrid`, zero within 3 cm of the goal). A
comparison of the heads, not a shipping candidate."""

PRESETS["diffusionvs-shortcut-pnp-residual-kf-abc"] = PRESETS[
    "diffusionvs-shortcut-pnp-residual-abc"
].replace(
    init="diffusionvs-shortcut-pnp-residual-abc",
    observation="detector:camera",
    corner_filter={"latency": 1},
)
"""The default policy fine-tuned for 600k more frames on the camera (`detector:camera`, one
frame of latency) behind its corner filter (`ServoPolicy.corner_filter`), so that it collects,
learns and validates on the filtered corners it acts on there. It ships, with its filter, only
if on validation seed 1 (100 episodes per set) its SR is at least the default's behind the same
filter on both B and C under both `gaussian:1:0` and `detector:camera`, and above it in their
sum. It did (`benchmarks/results/camera_validation.json`) and ships."""

for _head in ("diffusionvs", "regression"):
    PRESETS[f"{_head}-pnp-residual-kf-abc"] = PRESETS[f"{_head}-pnp-abc"].replace(
        init=f"{_head}-pnp-abc",
        frames=600_000,
        lr=3e-4,
        observed_teacher_radius=0.03,
        residual="pnp-hybrid",
        observation="detector:camera",
        corner_filter={"latency": 1},
    )
"""Diffusion against regression behind the corner filter on the camera: the shipped equal-budget
pair `diffusionvs-pnp-abc` / `regression-pnp-abc`, each fine-tuned for 600k frames at a third of
its rate as a residual on `pnp-hybrid` (zero within 3 cm) under `detector:camera` behind the
filter. A comparison of the heads, not a shipping candidate."""

PRESETS.update(
    {
        "mip-exact": _BASE.replace(objective="mip"),
        "mip-pose-exact": _BASE.replace(objective="mip", with_pose=True),
        "mip": NOISE_AWARE.replace(objective="mip", init="runs/table1/mip-exact/policy"),
        "mip-pose": NOISE_AWARE.replace(
            objective="mip", with_pose=True, init="runs/table1/mip-pose-exact/policy"
        ),
    }
)
"""Table I's MIP arm (the Minimal Iterative Policy of "Much Ado About Noising": two steps of
iterative regression with injected noise, `objective="mip"`): the diffusionvs / regression
recipe and budget exactly (stage 1 on exact corners, stage 2 fine-tuned on `detector`), so the
three heads differ only in the decoder's objective. Comparison arms, not shipping candidates,
so stage 2 starts from stage 1's run folder: `diffhead train --preset mip-exact --out
runs/table1/mip-exact`, then `--preset mip --out runs/table1/mip` (from the repository root)."""

NOT_SHIPPED: dict[str, str] = {
    "mip-exact": "stage 1 of Table I's MIP arm",
    "mip-pose-exact": "stage 1 of Table I's MIP arm with the pose",
    "mip": "Table I's MIP arm (a comparison of the heads)",
    "mip-pose": "Table I's MIP arm with the pose (a comparison of the heads)",
    "diffusionvs-pnp-residual-kf-abc": "the diffusion arm of the camera pair behind the filter",
    "regression-pnp-residual-kf-abc": "the regression arm of the camera pair behind the filter",
    "diffusionvs-shortcut-pnp-angle-residual-abc": "the diffusion arm of the residual Table I pair",
    "regression-pnp-angle-residual-abc": "the regression arm of the residual Table I pair",
    "diffusionvs-shortcut-pnp-abc-observed-all-long": "missed its rule: below "
    "diffusionvs-shortcut-pnp-abc on Set B and above it on C with 8 draws behind the filter "
    "(295 / 286 against 297 / 284 of 300 episodes each, validation seed 8)",
    "diffusionvs-shortcut-pnp-observed-abc": "stopped at 146k of its 1.5M frames to free a core "
    "for diffusionvs-shortcut-pnp-residual-abc; not evaluated",
    "regression-abc": "missed the -abc shipping rule on Set B",
    "diffusionvs-shortcut-pnp-abc-observed": "missed its rule: below "
    "diffusionvs-shortcut-pnp-abc on Sets B and C with 8 draws behind the filter (295 / 288 "
    "against 296 / 290 of 300 episodes each, validation seed 7)",
    "diffusionvs-shortcut-pnp-abc-observed-all": "missed its rule: above "
    "diffusionvs-shortcut-pnp-abc on Set C and below it on B with 8 draws behind the filter "
    "(295 / 291 against 296 / 290 of 300 episodes each, validation seed 7)",
    "diffusionvs-shortcut-pnp-abc-raw": "the ablation without pose-error features: below "
    "diffusionvs-shortcut-pnp-abc on Sets B and C (validation seed 1)",
    "diffusionvs-shortcut-pnp-abc-ft": "missed its rule: below diffusionvs-shortcut-pnp-abc on "
    "Sets B and C (96 / 85 % against 97 / 90 %, 300 episodes each, validation seed 1)",
    "diffusionvs-shortcut-pnp-angle-abc": "missed its rule: level with "
    "diffusionvs-shortcut-pnp-abc on Set B and below it on C (97 / 89 % against 97 / 90 %, 300 "
    "episodes each, validation seed 1)",
    "diffusionvs-shortcut-pnp-angle-wide-abc": "missed its rule: below "
    "diffusionvs-shortcut-pnp-abc on Sets B and C (96 / 87 % against 97 / 90 %, 300 episodes "
    "each, validation seed 1)",
    "diffusionvs-shortcut-pnp-angle-hist-abc": "missed its rule: above "
    "diffusionvs-shortcut-pnp-abc on Set B and below it on C (98 / 88 % against 97 / 90 %, 300 "
    "episodes each, validation seed 1; 16 stalls on C against 11)",
    "diffusionvs-shortcut-pnp-angle-turns-abc": "missed its rule: below "
    "diffusionvs-shortcut-pnp-abc on Sets B and C (95 / 88 % against 97 / 90 %, 300 episodes "
    "each, validation seed 1; more losses on goals turned over 150 deg, not fewer)",
    "diffusionvs-shortcut-narrow": "missed its rule: level with diffusionvs-shortcut on Set A "
    "(287 against 286 of 300 episodes, validation seed 1, detector), but at its 2 sampling steps "
    "one episode below its own 8 (287 against 288)",
    "diffusionvs-shortcut-pnp-angle-h2-abc": "missed its rule: below "
    "diffusionvs-shortcut-pnp-abc on Sets B and C (93 / 79 % against 97 / 90 %, 300 episodes "
    "each, validation seed 1; 30 lost tags and 30 stalls on C)",
    "diffusionvs-shortcut-pnp-angle-h4-abc": "missed its rule: level with "
    "diffusionvs-shortcut-pnp-abc on Set B and below it on C (97 / 88 % against 97 / 90 %, 300 "
    "episodes each, validation seed 1)",
    "diffusionvs-shortcut-w192": "missed its rule: one episode below diffusionvs-shortcut on "
    "Set A (286 against 287 of 300 episodes, validation seed 11, detector), and at its 2 "
    "sampling steps four below its own 8 (286 against 290); every miss a lost tag",
    "regression-pnp-angle-abc": "missed its rule: below regression-pnp-abc on Set C (B / C "
    "83 / 66 % against 81 / 69 %, 300 episodes each, validation seed 1)",
}
"""Presets kept to reproduce a comparison whose checkpoint is not shipped, and why."""


def preset(name: str) -> TrainConfig:
    """The TrainConfig of a shipped checkpoint."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    return PRESETS[name]
