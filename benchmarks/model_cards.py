"""Write the card of every shipped checkpoint, and the default policy's deployment settings,
into its files; the measured figures are read from the results JSON in benchmarks/results/.

    python benchmarks/model_cards.py           # write the cards (a file already right is kept)
    python benchmarks/model_cards.py --check   # exit 1 if a file's card or settings differ

A card is four one-line strings (`ServoPolicy.card`, `diffhead.models()`, `diffhead models`):
what the policy reads, what it is for, its measured success rate (with the observation model,
the episodes and the deployment setting it was measured with) and the command that measured
it. The default policy (`diffhead.cards.DEFAULT_POLICY`) also gets the deployment settings
its figures were measured with (`DEFAULT_DEPLOY`: the mean of 8 draws per plan behind the
visibility filter), which `ServoPolicy.load` restores, and so does the camera policy
(`DEPLOY`: the same and its corner filter).

Where a checkpoint's weights file embeds its config (the loader prefers the embedded one),
both files are written: the tensors as they were read, the config with its card
(`serialization.save_checkpoint`); the weights file's digest changes, its tensors' does not.
A checkpoint whose config lives in its JSON alone gets only that file rewritten. The pins
then need (tests/data/record_shipped_twists.py):

    python tests/data/record_shipped_twists.py --repin-file <every checkpoint this rewrote>
    python tests/data/record_shipped_twists.py --rerecord-twists <the default policy>

(this script prints the two commands with the names filled in). Only the "card" and "deploy"
keys of a config are touched, so it can run again after other edits of the shipped files.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import dataclass

from _common import ROOT

from diffhead.adapters import ServoPolicy, shipped_checkpoints
from diffhead.cards import DEFAULT_POLICY
from diffhead.serialization import (
    WEIGHTS_SHA256,
    atomic_write_json,
    checkpoint_paths,
    read_checkpoint,
    save_checkpoint,
)

RESULTS = ROOT / "benchmarks" / "results"
CHECKPOINTS = ROOT / "diffhead" / "checkpoints"
DEFAULT_DEPLOY = {"samples": 8, "safety": "visibility"}
"""The default policy's setting in its figures: the mean of 8 draws per plan, behind
`control.VisibilityFilter` (the `@samples=8@visibility` row of noise_residual.json)."""
CAMERA_POLICY = "diffusionvs-shortcut-pnp-residual-kf-abc"
DEPLOY = {
    DEFAULT_POLICY: DEFAULT_DEPLOY,
    CAMERA_POLICY: {**DEFAULT_DEPLOY, "corner_filter": {"latency": 1}},
}
"""The deployment settings each such checkpoint's figures were measured with (`ServoPolicy.
deploy_settings`); the corner filter's other parameters are `FILTER_DEFAULTS`, filled in as
the policy records them."""

CORNERS = "the 4 corners of one 0.2 m AprilTag in the current and the goal view"
PNP = CORNERS + " + the pose PnP estimates from them (nothing privileged)"
TRUE_POSE = CORNERS + " + the true pose T_dc (privileged: a camera does not give it)"
GRAPH = (
    "the 16 corners of the 2x2 board (four 0.09 m tags) in both views + the distance prior "
    "(ServoObs.distance: the goal camera's distance to the board, by PnP of the goal view)"
)
EXACT_STAGE = (
    "the 0.1 stage-1 checkpoint (600k frames on exact corners, before the board-plane fix): "
    "Table I's -exact row and the start of its noise-aware stage 2"
)

NOISE = "python benchmarks/noise.py"
COMMANDS = {
    "noise": NOISE,
    "noise_pnp": f"{NOISE} --rows diffusionvs-pnp-abc regression-pnp-abc "
    "diffusionvs-shortcut-abc pnp-pbvs pnp-hybrid --name noise_pnp",
    "noise_shortcut": f"{NOISE} --rows diffusionvs-shortcut pnp-pbvs pnp-hybrid "
    "--rendered diffusionvs-shortcut pnp-pbvs --name noise_shortcut",
    "noise_shortcut_pnp": f"{NOISE} --rows diffusionvs-shortcut-pnp-abc pnp-pbvs pnp-hybrid "
    "--rendered diffusionvs-shortcut-pnp-abc --name noise_shortcut_pnp",
    "noise_residual": f"{NOISE} --rows diffusionvs-shortcut-pnp-residual-abc@samples=8@visibility "
    "diffusionvs-shortcut-pnp-residual-abc@visibility diffusionvs-shortcut-pnp-residual-abc "
    "diffusionvs-shortcut-pnp-abc@samples=8@visibility pnp-pbvs pnp-hybrid "
    "pnp-hybrid@visibility --rendered "
    "diffusionvs-shortcut-pnp-residual-abc@samples=8@visibility --name noise_residual",
    "table1": "python benchmarks/table1.py",
    "camera": f"python benchmarks/camera.py --rows {CAMERA_POLICY}@kf --observations "
    "gaussian:0.5:0 gaussian:1:0 detector:camera",
    "table3": "diffhead --threads 2 compare --sets A B C --trials 100 "
    "--out benchmarks/results/table3.json",
    "ddpm_diagnosis": "python benchmarks/ddpm_diagnosis.py",
    "graph_noise": "python benchmarks/camera.py --rows pnp-hybrid@board=grid2x2 "
    "pnp-hybrid-kf@board=grid2x2 graphvs graphdiffvs "
    "runs/graph_noise/{graphvs,graphdiffvs}-s{1,2,3}/policy --observations detector "
    "gaussian:0.5:0 --name graph_noise (the runs: python benchmarks/graph_noise.py train)",
}
"""results file stem -> the command that wrote it (as benchmarks/README.md lists them)."""


@dataclass(frozen=True)
class Spec:
    """What a card says about one checkpoint: `reads` and `purpose` as written here; the
    measured figure from `source` (a results file stem), row `row` (default: the checkpoint's
    name), with `setting` saying how it acted where that is not its plain load."""

    reads: str
    purpose: str
    source: str
    row: str | None = None
    setting: str = ""


SPECS: dict[str, Spec] = {
    "diffusionvs-shortcut-pnp-residual-abc": Spec(
        PNP + "; adds the pnp-hybrid law's twist to its network's (a residual policy)",
        "the default for a real camera, on every sampling set: level with pnp-hybrid, which "
        "reads the same corners, not ahead of it",
        "noise_residual",
        row="diffusionvs-shortcut-pnp-residual-abc@samples=8@visibility",
        setting="8 draws averaged per plan behind the visibility filter, as it loads",
    ),
    CAMERA_POLICY: Spec(
        PNP + "; adds the pnp-hybrid law's twist to its network's (a residual policy); the "
        "corners through its Kalman corner filter (ServoPolicy.corner_filter), over frames",
        "the default fine-tuned behind the corner filter on the camera model: for a camera "
        "whose corners jitter frame to frame (set the filter's latency to your camera's)",
        "camera",
        row=f"{CAMERA_POLICY}@kf",
        setting="8 draws averaged per plan behind the visibility filter and the corner filter "
        "at the camera's latency, as it loads",
    ),
    "diffusionvs-shortcut-pnp-abc": Spec(
        PNP + ", and that pose's error as features",
        "the shortcut head on the PnP pose, Sets A, B, C; the residual default's starting point",
        "noise_shortcut_pnp",
        setting="one draw per plan, no filter",
    ),
    "diffusionvs-shortcut": Spec(
        CORNERS,
        "the best Set-A policy from the corners alone (shortcut head, 2 sampling steps)",
        "noise_shortcut",
    ),
    "diffusionvs-shortcut-abc": Spec(
        CORNERS,
        "diffusionvs-shortcut fine-tuned on Sets A, B, C (from the corners alone)",
        "noise_pnp",
    ),
    "diffusionvs-pnp-abc": Spec(
        PNP, "the flow head on the PnP pose, Sets A, B, C (from diffusionvs-pose)", "noise_pnp"
    ),
    "regression-pnp-abc": Spec(
        PNP, "the regression arm of diffusionvs-pnp-abc at equal budget", "noise_pnp"
    ),
    "diffusionvs": Spec(
        CORNERS,
        "the paper's DiffusionVS (flow head, Table I), fine-tuned on detector corners, Set A",
        "noise",
    ),
    "regression": Spec(
        CORNERS, "the paper's regression baseline (Table I) at diffusionvs's budget", "noise"
    ),
    "diffusionvs-pose": Spec(
        TRUE_POSE, "Table I's w/ Pose arm (diffusion): what a known pose gives", "noise"
    ),
    "regression-pose": Spec(
        TRUE_POSE, "Table I's w/ Pose arm (regression) at diffusionvs-pose's budget", "noise"
    ),
    "diffusionvs-abc": Spec(
        CORNERS, "diffusionvs fine-tuned on Sets A, B, C (from the corners alone)", "noise"
    ),
    "diffusionvs-exact": Spec(CORNERS, EXACT_STAGE, "table1"),
    "regression-exact": Spec(CORNERS, EXACT_STAGE, "table1"),
    "diffusionvs-pose-exact": Spec(TRUE_POSE, EXACT_STAGE, "table1"),
    "regression-pose-exact": Spec(TRUE_POSE, EXACT_STAGE, "table1"),
    "diffusionvs-ddpm": Spec(
        CORNERS,
        "the paper's DDPM head predicting the clean action (DDIM 10), trained on exact corners",
        "table1",
    ),
    "diffusionvs-ddpm-eps": Spec(
        CORNERS,
        "the paper's epsilon-prediction DDPM head, kept for benchmarks/ddpm_diagnosis.py: it "
        "does not servo",
        "ddpm_diagnosis",
    ),
    "graphvs": Spec(GRAPH, "Table III's GraphVS (CNS), fine-tuned from the CNS release", "table3"),
    "graphdiffvs": Spec(
        GRAPH, "Table III's GraphDiffVS: GraphVS with a diffusion head on its feature", "table3"
    ),
    "graphvs-detector": Spec(
        GRAPH,
        "graphvs fine-tuned on detector corners (384k frames): a graph policy for detected "
        "corners; pnp-hybrid on the same corners is far ahead on B / C",
        "graph_noise",
        row="runs/graph_noise/graphvs-s3/policy",
    ),
    "graphdiffvs-detector": Spec(
        GRAPH,
        "graphdiffvs fine-tuned on detector corners, graphvs-detector's equal-budget diffusion arm",
        "graph_noise",
        row="runs/graph_noise/graphdiffvs-s1/policy",
    ),
}
ANALYTIC_COLUMNS = {
    "camera": ("gaussian:0.5:0", "gaussian:1:0", "detector:camera"),
    "graph_noise": ("detector", "gaussian:0.5:0"),
}
"""The columns a card quotes from a results file that benchmarks/camera.py wrote."""


def _percent(values: list[float]) -> str:
    return " / ".join(f"{100 * v:.0f}" for v in values) + " %"


def measured(name: str, spec: Spec) -> str:
    """The card's measured line, read from benchmarks/results/<spec.source>.json."""
    data = json.loads((RESULTS / f"{spec.source}.json").read_text())
    where = f"benchmarks/results/{spec.source}.json"
    row = spec.row or name
    setting = f"; {spec.setting}" if spec.setting else ""
    if spec.source.startswith("noise"):
        cells = data["results"][row]
        sets = [s for s in "ABC" if f"{s}/detector" in cells]
        cfg = data["config"]
        return (
            f"SR {_percent([cells[f'{s}/detector']['sr'] for s in sets])} on Set "
            f"{' / '.join(sets)} under the detector model ({cfg['criterion']}; "
            f"{cfg['trials']} episodes per set, seed {cfg['seed']}{setting}), {where}"
        )
    if spec.source in ANALYTIC_COLUMNS:
        cells = data["results"][row]
        cfg = data["config"]
        parts = [
            f"{_percent([cells[f'{s}/{obs}']['sr'] for s in 'ABC'])} under {obs}"
            for obs in ANALYTIC_COLUMNS[spec.source]
        ]
        return (
            f"SR {'; '.join(parts)} on Set A / B / C ({cfg['criterion']}; "
            f"{cfg['trials']['analytic']} episodes per set, seed {cfg['seed']}{setting}), {where}"
        )
    if spec.source == "table1":
        r = data["results"][row]
        return (
            f"SR {_percent([r['sr']])} on Set {data['set']}, exact corners (TE < 1 cm and "
            f"RE < 1 deg; {data['trials']} episodes, seed {data['seed']}{setting}), {where}"
        )
    if spec.source == "table3":
        rows = {r["set"]: r for r in data["rows"] if r["method"] == row}
        sets = sorted(rows)
        return (
            f"SR {_percent([rows[s]['sr'] / 100 for s in sets])} on Set "
            f"{' / '.join(sets)}, exact corners ({data['criterion']}; {data['trials']} "
            f"episodes per set, seed {data['seed']}{setting}), {where}"
        )
    if spec.source == "ddpm_diagnosis":
        final = data["final"]["ddim10"]
        return (
            "no success rate on the evaluation seed; its DDIM-10 actions point "
            f"{final['v_angle_deg']:.0f} / {final['w_angle_deg']:.0f} deg off the expert's "
            f"(linear / angular, {data['envs']} states of seed {data['seed']}), {where}"
        )
    raise ValueError(f"no reader for results {spec.source!r}")


def card(name: str) -> dict:
    spec = SPECS[name]
    return {
        "reads": spec.reads,
        "purpose": spec.purpose,
        "measured": measured(name, spec),
        "command": COMMANDS[spec.source],
    }


def updated_config(name: str, config: dict) -> dict:
    """`config` with its card (and the default policy's deployment settings) set."""
    new = {**config, "card": card(name)}
    if name in DEPLOY:
        policy = ServoPolicy.from_config(config)  # its settings as the policy records them
        policy.apply_deploy_settings(DEPLOY[name])
        new["deploy"] = policy.deploy_settings()
    return new


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 on a difference")
    args = ap.parse_args()
    names = shipped_checkpoints()
    missing = sorted(set(names) - set(SPECS))
    if missing:
        raise SystemExit(f"no card spec for shipped checkpoint(s): {', '.join(missing)}")
    rewritten, differ, acts_otherwise = [], [], []
    for name in names:
        stem = CHECKPOINTS / name
        tensors, config, source = read_checkpoint(stem)
        new = updated_config(name, config)
        if new == config:
            continue
        differ.append(name)
        if new.get("deploy") != config.get("deploy"):
            acts_otherwise.append(name)
        if args.check:
            continue
        weights, json_path = checkpoint_paths(stem)
        if source == weights:  # the weights file embeds the config: rewrite both
            save_checkpoint(stem, tensors, new)
            rewritten.append(name)
        else:  # the JSON alone holds the config: rewrite it with the weights file's digest
            digest = hashlib.sha256(weights.read_bytes()).hexdigest()
            beside = {**new, WEIGHTS_SHA256: digest}
            atomic_write_json(json_path, beside, sort_keys=True)
        policy = ServoPolicy.load(name)  # loads as its card says
        assert policy.card == new["card"] and policy.deploy_settings() == new.get("deploy", {})
        print(f"{name}: {new['card']['measured']}")
    if args.check:
        if differ:
            print(f"cards out of date: {', '.join(differ)}; run benchmarks/model_cards.py")
        return 1 if differ else 0
    print(f"\nwrote {len(differ)} checkpoint configs ({len(rewritten)} weights files re-saved)")
    record = "python tests/data/record_shipped_twists.py"
    if rewritten:
        print(f"{record} --repin-file {' '.join(rewritten)}")
    if acts_otherwise:
        print(f"{record} --rerecord-twists {' '.join(acts_otherwise)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
