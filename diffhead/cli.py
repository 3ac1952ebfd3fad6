"""The `diffhead` command line: train, eval, demo, toy (see `diffhead <verb> --help`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _threads(n: int | None) -> None:
    if n is not None:
        import torch

        torch.set_num_threads(n)


def _saved(out: str, policy) -> None:
    print(f"saved {Path(out) / 'policy'}.safetensors/.json; "
          f"last log row: {json.dumps(policy.meta.get('final', {}))}")  # fmt: skip


def _cmd_train(args: argparse.Namespace) -> int:
    if args.backbone in ("graphvs", "graphdiffvs"):
        return _cmd_train_sequence(args)
    from diffhead.train import TrainConfig, train
    from diffhead.train.presets import preset

    cfg = preset(args.preset) if args.preset else TrainConfig()
    changes = {k: v for k, v in {
        "backbone": args.backbone, "head": args.head, "objective": args.objective,
        "frames": args.frames, "epochs": args.epochs, "seed": args.seed,
        "sampling": args.set,
    }.items() if v is not None}  # fmt: skip
    if args.with_pose:
        changes["with_pose"] = True
    if args.no_error_features:
        changes["with_error"] = False
    if args.prediction:
        changes["prediction"] = args.prediction
    if args.static:
        changes["static"] = True
    cfg = cfg.replace(**changes)
    _threads(args.threads)
    _saved(args.out, train(cfg, args.out, progress=not args.quiet))
    return 0


def _cmd_train_sequence(args: argparse.Namespace) -> int:
    from diffhead.train.sequence import SequenceConfig, train_sequence

    changes = {k: v for k, v in {
        "frames": args.frames, "seed": args.seed, "init_weights": args.init_weights,
        "num_envs": args.num_envs, "sampling": (args.set,) if args.set else None,
        "teacher": args.teacher,
    }.items() if v is not None}  # fmt: skip
    if args.init_weights:
        changes["init"] = args.init
    cfg = SequenceConfig(backbone=args.backbone, **changes)
    _threads(args.threads)
    _saved(args.out, train_sequence(cfg, args.out, progress=not args.quiet))
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from diffhead.adapters import ServoPolicy
    from diffhead.bench.compare import compare, format_table

    _threads(args.threads)
    sources = args.checkpoints or ["graphvs", "graphdiffvs"]
    policies = {name: ServoPolicy.load(src)
                for name, src in zip(["graphvs", "graphdiffvs"], sources, strict=True)}
    result = compare(policies, args.sets, trials=args.trials, seed=args.seed,
                     progress=not args.quiet)  # fmt: skip
    result["checkpoints"] = [str(s) for s in sources]
    print(format_table(result))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


def _load_policy(args: argparse.Namespace):
    if args.controller:
        from diffhead.control import make_controller

        return make_controller(args.controller)
    from diffhead.adapters import ServoPolicy

    return ServoPolicy.load(args.checkpoint)


def _cmd_eval(args: argparse.Namespace) -> int:
    from diffhead.bench import evaluate

    _threads(args.threads)
    policy = _load_policy(args)
    name = args.controller or Path(str(args.checkpoint)).name
    report = evaluate(policy, args.set, trials=args.trials, seed=args.seed, render=args.render,
                      pixel_noise=args.pixel_noise)  # fmt: skip
    print(report)
    out = Path(args.out) if args.out else Path("benchmarks/results") / (
        f"eval-{name}-{args.set}{'-render' if args.render else ''}.json")
    report.save(out)
    print(f"wrote {out}")
    if args.plot:
        report.plot(args.plot)
        print(f"wrote {args.plot}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from diffhead.demo import run_demo

    _threads(args.threads)
    run_demo(args.out)
    return 0


def _cmd_toy(args: argparse.Namespace) -> int:
    from diffhead.toy import run_toy

    _threads(args.threads)
    run_toy(args.out, seconds=args.seconds, seed=args.seed)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from diffhead.control import CONTROLLERS

    p = argparse.ArgumentParser(prog="diffhead", description=__doc__)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    sub = p.add_subparsers(dest="verb", required=True)

    t = sub.add_parser("train", help="train a servo policy (online by default)")
    t.add_argument("--preset", help="a shipped checkpoint's preset: diffusionvs, "
                   "diffusionvs-ddpm, regression, diffusionvs-pose, regression-pose")
    t.add_argument("--backbone", choices=["corners", "graphvs", "graphdiffvs"],
                   help="graphvs / graphdiffvs: the CNS-style sequence trainer (2x2 board)")
    t.add_argument("--init-weights", help="graphvs/graphdiffvs: start the encoder + backbone "
                   "from the CNS release weights at this path")
    t.add_argument("--init", choices=["cns-encoder", "cns"], default="cns-encoder",
                   help="with --init-weights: cns-encoder (default) gives both arms a random "
                   "decoder; cns also keeps CNS's GraphVS decoder")
    t.add_argument("--num-envs", type=int, help="graphvs/graphdiffvs: parallel envs")
    t.add_argument("--teacher", choices=["pbvs", "hybrid"],
                   help="graphvs/graphdiffvs: straight-line PBVS (default, CNS's) or the "
                   "visibility-keeping hybrid expert")
    t.add_argument("--head", choices=["diffusion", "regression"])
    t.add_argument("--objective", choices=["flow", "ddpm"])
    t.add_argument("--with-pose", action="store_true", help="append the true relative pose")
    t.add_argument("--static", action="store_true", help="static dataset baseline (Table V)")
    t.add_argument("--no-error-features", action="store_true",
                   help="condition on the paper's eq. 5 [x_c, x_d] only")
    t.add_argument("--prediction", choices=["data", "velocity"],
                   help="flow head output (default data; velocity = Algorithm 1 unweighted)")
    t.add_argument("--epochs", type=int, help="static: passes over the dataset")
    t.add_argument("--frames", type=int, help="frame budget (labelled frames collected)")
    t.add_argument("--set", choices=["A", "B", "C"], help="sampling set to train on")
    t.add_argument("--seed", type=int)
    t.add_argument("--out", required=True, help="run folder (resumes what is there)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(fn=_cmd_train)

    e = sub.add_parser("eval", help="evaluate a checkpoint or a classical controller")
    who = e.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", help="a checkpoint path or a shipped name")
    who.add_argument("--controller", choices=sorted(CONTROLLERS))
    e.add_argument("--set", default="A", choices=["A", "B", "C"])
    e.add_argument("--trials", type=int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--render", action="store_true", help="PyBullet images + tag detection")
    e.add_argument("--pixel-noise", type=float, default=0.0, help="corner noise std (px)")
    e.add_argument("--out", help="report JSON (default benchmarks/results/eval-*.json)")
    e.add_argument("--plot", help="also write the report's PNG here")
    e.set_defaults(fn=_cmd_eval)

    c = sub.add_parser("compare", help="Table III: GraphVS vs GraphDiffVS on Sets A, B, C")
    c.add_argument("--backbone", choices=["graphvs"], default="graphvs")
    c.add_argument("--sets", nargs="+", default=["A", "B", "C"], choices=["A", "B", "C"])
    c.add_argument("--trials", type=int, default=100)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--checkpoints", nargs=2, metavar=("GRAPHVS", "GRAPHDIFFVS"),
                   help="checkpoint paths (default: the shipped graphvs, graphdiffvs)")
    c.add_argument("--out", default="benchmarks/results/table3.json")
    c.add_argument("--quiet", action="store_true", help="no progress bars")
    c.set_defaults(fn=_cmd_compare)

    d = sub.add_parser("demo", help="the main job: shipped checkpoints on Set A, rendered runs")
    d.add_argument("--out", default="demo_out")
    d.set_defaults(fn=_cmd_demo)

    y = sub.add_parser("toy", help="the core claim in miniature: a bimodal target")
    y.add_argument("--out", default="demo_out")
    y.add_argument("--seconds", type=float, default=20.0)
    y.add_argument("--seed", type=int, default=0)
    y.set_defaults(fn=_cmd_toy)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.fn(args))


if __name__ == "__main__":
    sys.exit(main())
