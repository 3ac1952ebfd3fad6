"""The `diffhead` command line: train, train-sequence, eval, compare, calibrate-detector, demo,
toy, models (see `diffhead <verb> --help`; `python -m diffhead` is the same). Every flag of a
verb is read by that verb; results go where `--out` says (defaults under the current
directory's eval_out/, compare_out/, demo_out/). Results are printed on stdout; progress (a bar
on a terminal, a line every 10 % elsewhere) and the library's log records go to stderr, and
`--quiet` leaves only warnings there."""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import logging
import sys
import warnings
from pathlib import Path

__all__ = ["build_parser", "main"]


def _threads(n: int | None) -> None:
    if n is not None:
        import torch

        torch.set_num_threads(n)


def _write_json(path: Path, value: object, *, indent: int) -> None:
    """`value` as JSON in `path`, whole or not at all: an interrupted verb never leaves half a
    result file."""
    from diffhead.serialization import atomic_write_json

    atomic_write_json(path, value, indent=indent)


def _thread_count(text: str) -> int:
    """argparse type of --threads: an int >= 1."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be an int >= 1, got {text!r}")
    return n


def _run_folder(text: str) -> str:
    """argparse type of a training verb's --out: not empty (that would train into, and sweep,
    the current folder)."""
    if not text:
        raise argparse.ArgumentTypeError("must name the run folder, got ''")
    return text


def _saved(out: str, policy) -> None:
    print(
        f"saved {Path(out) / 'policy'}.safetensors/.json; "
        f"last log row: {json.dumps(policy.meta.get('final', {}))}"
    )


# `train` flags the online and static trainers read, refused by the deprecated
# `train --backbone graphvs|graphdiffvs` spelling of `train-sequence`
_ONLINE_ONLY = (
    "preset",
    "head",
    "objective",
    "with_pose",
    "estimate_pose",
    "with_pose_error",
    "rotation_error",
    "hard_turns",
    "observed_teacher_radius",
    "residual",
    "static",
    "no_error_features",
    "prediction",
    "epochs",
    "observation",
    "n_obs",
    "warmup_frames",
    "workers",
    "address",
)
# hidden `train` flags, kept for that deprecated spelling only: `train-sequence` has them
_SEQUENCE_ONLY = ("init_weights", "init", "num_envs", "teacher")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _refuse(args: argparse.Namespace, names: tuple[str, ...], where: str) -> None:
    """ValueError naming every flag of `names` given on the command line (not None / False):
    `where` (a verb, a backbone) does not read them, and a flag must never be silently ignored."""
    given = [_flag(n) for n in names if getattr(args, n, None) not in (None, False)]
    if given:
        verb = "does" if len(given) == 1 else "do"
        raise ValueError(f"{' '.join(given)} {verb} not apply to {where}")


def _deprecated(message: str) -> None:
    """A DeprecationWarning for a deprecated spelling; `main` shows it on stderr (Python hides
    DeprecationWarnings outside __main__ by default)."""
    warnings.warn(message, DeprecationWarning, stacklevel=3)


def _given(args: argparse.Namespace, **fields) -> dict:
    """The config changes a training command asks for: `fields` and the flags every training
    verb has (`_run_flags`), those given (not None)."""
    every = {"frames": args.frames, "seed": args.seed, "checkpoint_every": args.checkpoint_every}
    return {k: v for k, v in {**fields, **every}.items() if v is not None}


def _cmd_train(args: argparse.Namespace) -> int:
    from diffhead.adapters import ENCODERS

    if args.backbone in ENCODERS.backbones("sequence"):
        _deprecated(
            f"diffhead train --backbone {args.backbone} is deprecated: use "
            f"diffhead train-sequence --backbone {args.backbone}"
        )
        _refuse(args, _ONLINE_ONLY, f"--backbone {args.backbone} (the sequence trainer)")
        return _cmd_train_sequence(args)
    from diffhead.train import TrainConfig, train
    from diffhead.train.presets import preset

    where = f"--backbone {args.backbone or 'corners'} (the online trainer; see train-sequence)"
    _refuse(args, _SEQUENCE_ONLY, where)
    cfg = preset(args.preset) if args.preset else TrainConfig()
    changes = _given(
        args,
        backbone=args.backbone,
        head=args.head,
        objective=args.objective,
        epochs=args.epochs,
        sampling=args.set,
        observation=args.observation,
        n_obs=args.n_obs,
        warmup_frames=args.warmup_frames,
        prediction=args.prediction,
        with_pose=args.with_pose,  # the switches below are None unless given (default=None)
        estimate_pose=args.estimate_pose,
        with_pose_error=args.with_pose_error,
        rotation_error=args.rotation_error,
        hard_turns=args.hard_turns,
        observed_teacher_radius=args.observed_teacher_radius,
        residual=args.residual,
        static=args.static,
        workers=args.workers,
        address=args.address,
    )
    if args.no_error_features:
        changes["with_error"] = False
    final = {k: changes.get(k, getattr(cfg, k)) for k in ("static", "head", "frames")}
    if args.epochs is not None and not final["static"]:
        raise ValueError("--epochs applies to --static runs only (online runs count --frames)")
    if args.warmup_frames is not None and final["static"]:
        raise ValueError("--warmup-frames does not apply to --static runs (they have no warm-up)")
    if args.objective is not None and final["head"] == "regression":
        raise ValueError("--objective does not apply to a regression head")
    warmup, frames = changes.get("warmup_frames", cfg.warmup_frames), final["frames"]
    if not final["static"] and isinstance(frames, int) and frames >= 1 and warmup >= frames:
        raise ValueError(
            f"warmup_frames must be in [0, frames), got {warmup} with --frames {frames}; "
            f"give a shorter warm-up with --warmup-frames N (0 <= N < {frames})"
        )
    cfg = cfg.replace(**changes)
    _threads(args.threads)
    _saved(args.out, train(cfg, args.out, progress=not args.quiet))
    return 0


def _cmd_train_sequence(args: argparse.Namespace) -> int:
    from diffhead.train import sequence

    width = getattr(args, "width", None)  # the deprecated `train --backbone` spelling has none
    if width is not None and (args.backbone or "graphvs") != "graphdiffvs":
        raise ValueError("--width is the diffusion head's width: it applies to graphdiffvs only")
    changes = _given(
        args,
        init_weights=args.init_weights,
        num_envs=args.num_envs,
        sampling=tuple(args.set) if args.set else None,
        teacher=args.teacher,
        width=width,
        observation=getattr(args, "observation", None),  # the deprecated spelling refuses it
        objective=getattr(args, "objective", None),
    )
    if args.init is not None and not args.init_weights:
        raise ValueError(
            "--init needs --init-weights (the CNS release weights, or with --init checkpoint "
            "a diffhead checkpoint, to start from)"
        )
    if args.init_weights:
        changes["init"] = args.init or "cns-encoder"
    cfg = sequence.SequenceConfig(backbone=args.backbone or "graphvs", **changes)
    _threads(args.threads)
    _saved(args.out, sequence.train_sequence(cfg, args.out, progress=not args.quiet))
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from diffhead.adapters import ServoPolicy
    from diffhead.bench.compare import compare, format_table

    if args.backbone is not None:
        _deprecated(
            "diffhead compare --backbone is deprecated and does nothing: compare always "
            "runs GraphVS against GraphDiffVS (--checkpoints names the two)"
        )
    _threads(args.threads)
    sources = args.checkpoints or ["graphvs", "graphdiffvs"]
    policies = {
        name: ServoPolicy.load(src)
        for name, src in zip(["graphvs", "graphdiffvs"], sources, strict=True)
    }
    if args.visibility_filter:
        from diffhead.control import VisibilityFilter

        policies = {name: VisibilityFilter(policy) for name, policy in policies.items()}
    result = compare(
        policies, args.sets, trials=args.trials, seed=args.seed, progress=not args.quiet
    )
    result["checkpoints"] = [str(s) for s in sources]
    result["visibility_filter"] = bool(args.visibility_filter)
    print(format_table(result))
    out = Path(args.out)
    _write_json(out, result, indent=2)
    print(f"wrote {out}")
    return 0


def _load_policy(args: argparse.Namespace):
    """The evaluated policy: a controller or a checkpoint (with its `--samples`), wrapped in
    `control.VisibilityFilter` with `--visibility-filter`."""
    from diffhead.control import VisibilityFilter, make_controller

    if args.controller:
        for flag, value in (("--samples", args.samples), ("--n-act", args.n_act)):
            if value is not None:
                raise ValueError(f"{flag} applies to a --checkpoint, not a controller")
        policy = make_controller(args.controller, board=args.board)
    else:
        from diffhead.adapters import ServoPolicy

        policy = ServoPolicy.load(args.checkpoint, n_act=args.n_act)
        if args.samples is not None:
            if not hasattr(policy.decoder, "samples"):
                raise ValueError(f"--samples: a {type(policy.decoder).__name__} draws no samples")
            policy.decoder.samples = args.samples
    return VisibilityFilter(policy, board=args.board) if args.visibility_filter else policy


def _cmd_eval(args: argparse.Namespace) -> int:
    from diffhead.bench import evaluate
    from diffhead.bench.report import observation_name

    _threads(args.threads)
    policy = _load_policy(args)
    name = args.controller or Path(str(args.checkpoint)).name
    name += f"-samples{args.samples}" if args.samples is not None else ""
    name += f"-nact{args.n_act}" if args.n_act is not None else ""
    name += "-visibility" if args.visibility_filter else ""
    name += f"-steps{args.max_steps}" if args.max_steps is not None else ""
    report = evaluate(
        policy,
        args.set,
        trials=args.trials,
        seed=args.seed,
        observation=args.observation,
        board=args.board,
        max_steps=args.max_steps,
        render=args.render or None,  # deprecated spellings, mapped by the world
        pixel_noise=args.pixel_noise or None,
        progress=not args.quiet,
    )
    observation = observation_name(report.config)
    print(report)
    tag = observation.replace(":", "-").replace("/", "_")
    out = Path(args.out) if args.out else Path("eval_out") / f"eval-{name}-{args.set}-{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    report.save(out)
    print(f"wrote {out}")
    if args.plot:
        report.plot(args.plot)
        print(f"wrote {args.plot}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from diffhead.sim.calibrate import fit_detector_model, measure_detector
    from diffhead.sim.detect import DEFAULT_REFINE
    from diffhead.sim.observation import DetectorParams

    _threads(args.threads)
    if args.camera is not None:
        _refuse(args, ("refine", "supersample"), "calibrate-detector --camera (the camera's own)")
        return _calibrate_camera(args)
    args.refine = DEFAULT_REFINE if args.refine is None else args.refine
    args.supersample = 1 if args.supersample is None else args.supersample
    command = "diffhead calibrate-detector " + " ".join(
        f"--{k.replace('_', '-')} {v}"
        for k, v in (
            ("poses_per_set", args.poses_per_set),
            ("refine", args.refine),
            ("supersample", args.supersample),
            ("seed", args.seed),
        )
    )
    m = measure_detector(
        args.poses_per_set,
        refine=args.refine,
        supersample=args.supersample,
        seed=args.seed,
        progress=not args.quiet,
    )
    model = fit_detector_model(
        m,
        refine=args.refine,
        supersample=args.supersample,
        calibration={"command": command, "seed": args.seed, "poses_per_set": args.poses_per_set},
    )
    DetectorParams(model)  # refuse to write a model that would not load
    out = Path(args.out if args.out is not None else "detector_model.json")
    _write_json(out, model, indent=1)
    print(json.dumps({k: v for k, v in model.items() if k != "calibration"}, indent=1))
    print(f"wrote {out}")
    return 0


def _calibrate_camera(args: argparse.Namespace) -> int:
    from diffhead.sim.calibrate_camera import fit_camera_detector, measure_camera
    from diffhead.sim.camera_detector import CameraDetectorParams
    from diffhead.sim.camera_model import CameraModel

    model = CameraModel.parse(args.camera or None)
    command = (
        f"diffhead calibrate-detector --camera '{args.camera}' --poses-per-set "
        f"{args.poses_per_set} --seed {args.seed}"
    )
    m = measure_camera(model, args.poses_per_set, seed=args.seed, progress=not args.quiet)
    params = fit_camera_detector(
        m,
        model,
        calibration={"command": command, "seed": args.seed, "poses_per_set": args.poses_per_set},
    )
    CameraDetectorParams(params)  # refuse to write a model that would not load
    out = Path(args.out if args.out is not None else "detector_camera.json")
    _write_json(out, params, indent=1)
    shown = {k: v for k, v in params.items() if k not in ("field", "jitter_correlation")}
    print(json.dumps(shown, indent=1))
    print(f"wrote {out}")
    return 0


def _cmd_models(args: argparse.Namespace) -> int:
    from diffhead.cards import models

    cards = models()
    if args.json:
        print(json.dumps([dataclasses.asdict(c) for c in cards], indent=2))
    else:
        print("\n\n".join(str(c) for c in cards))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from diffhead.demo import run_demo

    _threads(args.threads)
    run_demo(args.out, progress=not args.quiet)
    return 0


def _cmd_toy(args: argparse.Namespace) -> int:
    from diffhead.toy import run_toy

    _threads(args.threads)
    run_toy(args.out, seconds=args.seconds, seed=args.seed, progress=not args.quiet)
    return 0


def _observation(spec: str) -> str:
    """argparse type: an observation model name, validated by the library."""
    from diffhead.sim.observation import check_observation

    try:
        return check_observation(spec)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _set_mixes() -> list[str]:
    """--set choices: one sampling set or several mixed, letters in table order."""
    from diffhead.sim import SAMPLING_SETS

    names = sorted(SAMPLING_SETS)
    return ["".join(c) for k in range(1, len(names) + 1) for c in itertools.combinations(names, k)]


def _run_flags(p: argparse.ArgumentParser) -> None:
    """The flags of every training verb: budget, seed, run folder, checkpoints, progress."""
    p.add_argument("--frames", type=int, help="frame budget (labelled frames collected)")
    p.add_argument("--seed", type=int)
    p.add_argument(
        "--out", required=True, type=_run_folder, help="run folder (resumes what is there)"
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        help="frames between resume checkpoints "
        "(default: the config's; a killed run loses at most this much)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")


def build_parser() -> argparse.ArgumentParser:
    import diffhead
    from diffhead.adapters import DECODERS, ENCODERS
    from diffhead.backbones.corners import ROTATION_ERRORS
    from diffhead.control import CONTROLLERS, IMAGE_ONLY
    from diffhead.heads import DIFFUSION_OBJECTIVES, FLOW_PREDICTIONS
    from diffhead.sim import BOARD_PRESETS
    from diffhead.sim.detect import DEFAULT_REFINE, REFINE_METHODS

    p = argparse.ArgumentParser(prog="diffhead", description=__doc__)
    p.add_argument("--version", action="version", version=f"diffhead {diffhead.__version__}")
    p.add_argument(
        "--threads",
        type=_thread_count,
        default=None,
        help="torch threads (default: torch's); also accepted after the verb",
    )
    sub = p.add_subparsers(dest="verb", required=True)

    from diffhead.train.sequence import INITS, TEACHERS

    weight_inits = [i for i in INITS if i != "scratch"]  # the inits that read --init-weights
    online, sequence = ENCODERS.backbones("online"), ENCODERS.backbones("sequence")
    t = sub.add_parser(
        "train",
        help="train a corner-MLP policy, online (paper Algorithm 1) or --static",
        description="Online or static training of a registered online backbone "
        f"({', '.join(online)}); GraphVS / GraphDiffVS train with `diffhead train-sequence`.",
    )
    t.add_argument(
        "--preset",
        help="a training preset (diffhead.train.presets), e.g. diffusionvs, regression, "
        "diffusionvs-pose, diffusionvs-abc, diffusionvs-ddpm, diffusionvs-shortcut",
    )
    t.add_argument(
        "--backbone",
        choices=online + sequence,
        metavar="{" + ",".join(online) + "}",
        help=f"encoder (default corners; {' / '.join(sequence)} here are a deprecated "
        "spelling of train-sequence)",
    )
    # the deprecated spelling's flags (see train-sequence), refused for online runs
    t.add_argument("--init-weights", help=argparse.SUPPRESS)
    t.add_argument("--init", choices=weight_inits, help=argparse.SUPPRESS)
    t.add_argument("--num-envs", type=int, help=argparse.SUPPRESS)
    t.add_argument("--teacher", choices=TEACHERS, help=argparse.SUPPRESS)
    t.add_argument("--head", choices=DECODERS.names("online"))
    t.add_argument("--objective", choices=DIFFUSION_OBJECTIVES)
    # config switches: None unless given, so `_given` passes on only the ones on the line
    t.add_argument(
        "--with-pose", action="store_true", default=None, help="append the true relative pose"
    )
    t.add_argument(
        "--estimate-pose",
        action="store_true",
        default=None,
        help="with --with-pose: the pose PnP estimates from the observed corners, not the true one",
    )
    t.add_argument(
        "--with-pose-error",
        action="store_true",
        default=None,
        help="with --with-pose: also the pose error as direction and log-magnitude features",
    )
    t.add_argument(
        "--rotation-error",
        choices=ROTATION_ERRORS,
        default=None,
        help="with --with-pose-error: the rotation magnitude, the angle (default) or its sine",
    )
    t.add_argument(
        "--hard-turns",
        type=float,
        default=None,
        metavar="P",
        help="probability that a training goal is redrawn until turned over 150 deg (default 0)",
    )
    t.add_argument(
        "--observed-teacher-radius",
        type=float,
        default=None,
        metavar="M",
        help="label states truly within M metres of the goal by the expert law on the PnP "
        "estimate of the observed corners, as pnp-hybrid acts (default 0: off)",
    )
    t.add_argument(
        "--residual",
        choices=IMAGE_ONLY,
        default=None,
        help="the policy adds this image-only law's twist to its network's, which learns the "
        "correction (default: none)",
    )
    t.add_argument(
        "--static", action="store_true", default=None, help="static dataset baseline (Table V)"
    )
    t.add_argument(
        "--no-error-features",
        action="store_true",
        help="condition on the paper's eq. 5 [x_c, x_d] only",
    )
    t.add_argument(
        "--prediction",
        choices=FLOW_PREDICTIONS,
        help="what the head predicts: flow / shortcut data (default) or velocity (Algorithm 1 "
        "unweighted); DDPM data (the clean action; default: the noise)",
    )
    t.add_argument("--epochs", type=int, help="static: passes over the dataset")
    t.add_argument(
        "--warmup-frames",
        type=int,
        help="online: frames collected before the first gradient step (default: the "
        "config's, 10,000; must be below --frames)",
    )
    t.add_argument(
        "--set",
        choices=_set_mixes(),
        help="sampling set to train on (several letters: mixed per env)",
    )
    t.add_argument(
        "--observation",
        type=_observation,
        help="what the student sees: exact, "
        "gaussian:<px>, detector[:<path>], rendered[:<refine>] (labels always come "
        "from the true state)",
    )
    t.add_argument("--n-obs", type=int, help="frames of corner history the policy reads")
    t.add_argument(
        "--workers",
        type=int,
        help="collector workers: Ray actors, each with the config's num_envs envs (extra "
        "'distributed'; default 0: collect in this process)",
    )
    t.add_argument(
        "--address",
        help="Ray cluster address for the workers ('auto', or host:port as `ray start --head` "
        "prints; default: a local Ray instance for the run)",
    )
    _run_flags(t)
    t.set_defaults(fn=_cmd_train)

    q = sub.add_parser(
        "train-sequence",
        help="train GraphVS / GraphDiffVS on-policy with truncated BPTT, as CNS trains",
        description="Sequence training of a registered sequence backbone "
        f"({', '.join(sequence)}) on the 2x2 board.",
    )
    q.add_argument("--backbone", choices=sequence, default="graphvs", help="default graphvs")
    q.add_argument(
        "--init-weights",
        help="start the encoder + backbone from the CNS release weights at this path (or, "
        "with --init checkpoint, the whole net from a diffhead checkpoint: a path or a "
        "shipped name)",
    )
    q.add_argument(
        "--init",
        choices=weight_inits,
        help="with --init-weights: cns-encoder (default) gives both arms a random "
        "decoder; cns also keeps CNS's GraphVS decoder; checkpoint fine-tunes a trained "
        "policy of the same backbone",
    )
    q.add_argument(
        "--objective",
        choices=DIFFUSION_OBJECTIVES,
        help="graphdiffvs: the diffusion head's objective (default flow; mip: the two-step "
        "iterative regression arm)",
    )
    q.add_argument(
        "--observation",
        type=_observation,
        help="what the net sees while training and validating: exact (default), "
        "gaussian:<px>[:<goal_px>], detector[:<path>], detector:camera, ... "
        "(labels always come from the true pose)",
    )
    q.add_argument("--num-envs", type=int, help="parallel envs (split evenly over the sets)")
    q.add_argument(
        "--width", type=int, help="graphdiffvs: the diffusion head's width (default 256)"
    )
    q.add_argument(
        "--teacher",
        choices=TEACHERS,
        help="straight-line PBVS (default, CNS's) or the visibility-keeping hybrid expert",
    )
    q.add_argument(
        "--set",
        choices=_set_mixes(),
        help="sampling sets to train on (default ABC; the envs split evenly over them)",
    )
    _run_flags(q)
    q.set_defaults(fn=_cmd_train_sequence)

    e = sub.add_parser("eval", help="evaluate a checkpoint or a classical controller")
    who = e.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", help="a checkpoint path or a shipped name")
    who.add_argument("--controller", choices=sorted(CONTROLLERS))
    e.add_argument("--set", default="A", choices=["A", "B", "C"])
    e.add_argument("--trials", type=int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument(
        "--observation",
        type=_observation,
        default="exact",
        help="exact (default), gaussian:<px>, detector[:<path>], "
        "rendered[:<refine>[:<supersample>]]",
    )
    e.add_argument(
        "--board",
        choices=sorted(BOARD_PRESETS),
        help="board (default: the checkpoint's, or one 0.2 m tag)",
    )
    e.add_argument(
        "--render", action="store_true", help="deprecated: --observation rendered:subpix"
    )
    e.add_argument(
        "--pixel-noise", type=float, default=0.0, help="deprecated: --observation gaussian:<px>:0"
    )
    e.add_argument(
        "--samples",
        type=int,
        help="a diffusion checkpoint's plan as the mean of this many draws "
        "(DiffusionDecoder.samples; default 1)",
    )
    e.add_argument(
        "--n-act",
        type=int,
        help="a checkpoint's twists executed per plan (default the checkpoint's)",
    )
    e.add_argument(
        "--visibility-filter",
        action="store_true",
        help="pass the twists through control.VisibilityFilter (corners kept 10 px inside "
        "the image, the camera 0.2 m above the board)",
    )
    e.add_argument(
        "--max-steps",
        type=int,
        help="control steps per episode before the timeout (default control.defaults."
        "MAX_STEPS, 200: 10 s; every table uses it)",
    )
    e.add_argument("--out", help="report JSON (default eval_out/eval-<name>-<set>-<obs>.json)")
    e.add_argument("--plot", help="also write the report's PNG here")
    e.add_argument("--quiet", action="store_true", help="no progress output")
    e.set_defaults(fn=_cmd_eval)

    c = sub.add_parser("compare", help="Table III: GraphVS vs GraphDiffVS on Sets A, B, C")
    c.add_argument("--backbone", help=argparse.SUPPRESS)  # deprecated: always the pair
    c.add_argument("--sets", nargs="+", default=["A", "B", "C"], choices=["A", "B", "C"])
    c.add_argument("--trials", type=int, default=100)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--checkpoints",
        nargs=2,
        metavar=("GRAPHVS", "GRAPHDIFFVS"),
        help="checkpoint paths (default: the shipped graphvs, graphdiffvs)",
    )
    c.add_argument(
        "--out",
        default="compare_out/table3.json",
        help="result JSON (default compare_out/table3.json)",
    )
    c.add_argument(
        "--visibility-filter",
        action="store_true",
        help="both policies behind control.VisibilityFilter (each on its own board)",
    )
    c.add_argument("--quiet", action="store_true", help="no progress output")
    c.set_defaults(fn=_cmd_compare)

    k = sub.add_parser(
        "calibrate-detector",
        help="fit the `detector` observation model to "
        "PyBullet renders + OpenCV detections (Sets A-C, both boards)",
    )
    k.add_argument(
        "--out",
        default=None,
        help="model JSON to write (default detector_model.json, with --camera "
        "detector_camera.json)",
    )
    k.add_argument(
        "--camera",
        nargs="?",
        const="",
        default=None,
        metavar="KEY=VALUE[:...]",
        help="fit `detector:camera` instead, on frames of this camera "
        "(`rendered:camera`'s parameters; none: its defaults); the camera then fixes the "
        "refinement and supersampling, so --refine and --supersample are refused with it",
    )
    k.add_argument("--poses-per-set", type=int, default=150)
    k.add_argument(
        "--refine", choices=REFINE_METHODS, default=None, help=f"default {DEFAULT_REFINE}"
    )
    k.add_argument("--supersample", type=int, default=None, help="default 1")
    k.add_argument(
        "--seed",
        type=int,
        default=0,
        help="calibration seed (validation uses another; see benchmarks/detector_model.py)",
    )
    k.add_argument("--quiet", action="store_true", help="no progress output")
    k.set_defaults(fn=_cmd_calibrate)

    m = sub.add_parser("models", help="the shipped policies, their cards and the default")
    m.add_argument("--json", action="store_true", help="as JSON, one object per policy")
    m.set_defaults(fn=_cmd_models)

    d = sub.add_parser("demo", help="the main job: shipped checkpoints on Set A, rendered runs")
    d.add_argument("--out", default="demo_out")
    d.add_argument("--quiet", action="store_true", help="no progress output")
    d.set_defaults(fn=_cmd_demo)

    y = sub.add_parser("toy", help="the core claim in miniature: a bimodal target")
    y.add_argument("--out", default="demo_out")
    y.add_argument("--seconds", type=float, default=20.0)
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--quiet", action="store_true", help="no progress output")
    y.set_defaults(fn=_cmd_toy)
    for verb in sub.choices.values():  # --threads before or after the verb
        verb.add_argument(
            "--threads",
            type=_thread_count,
            default=argparse.SUPPRESS,
            help="torch threads (default: torch's)",
        )
    return p


class _Logging:
    """For one verb: the `diffhead` loggers' INFO records (WARNING with `--quiet`) on stderr,
    as bare lines; the library itself configures no handler. Undone on exit, so that `main`
    called twice in one process does not print a record twice."""

    def __init__(self, quiet: bool) -> None:
        self.logger = logging.getLogger("diffhead")
        self.level = logging.WARNING if quiet else logging.INFO

    def __enter__(self) -> _Logging:
        self.handler = logging.StreamHandler(sys.stderr)
        self.handler.setFormatter(logging.Formatter("%(message)s"))
        self.saved = self.logger.level
        self.logger.addHandler(self.handler)
        self.logger.setLevel(self.level)
        return self

    def __exit__(self, *exc: object) -> None:
        self.logger.removeHandler(self.handler)
        self.logger.setLevel(self.saved)


def main(argv: list[str] | None = None) -> int:
    """Run one verb; a library error (ValueError; an OSError such as a missing checkpoint or
    a run folder locked by another process; FloatingPointError, a diverged run) prints
    `diffhead: error: ...` and exits 2, as argparse does for a bad argument."""
    parser = build_parser()
    args = parser.parse_args(argv)
    with warnings.catch_warnings(), _Logging(getattr(args, "quiet", False)):
        # a deprecated spelling is shown, not filtered out
        warnings.filterwarnings("default", category=DeprecationWarning, module=r"diffhead\b")
        try:
            return int(args.fn(args))
        except (ValueError, OSError, FloatingPointError) as err:
            parser.exit(2, f"{parser.prog}: error: {err}\n")


if __name__ == "__main__":
    sys.exit(main())
