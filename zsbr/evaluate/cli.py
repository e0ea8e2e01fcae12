"""`zsbr evaluate RUN`: success rate of a trained run in robosuite; `zsbr compare RUN...`: the table."""

from __future__ import annotations

from pathlib import Path


def register(subparsers, common) -> None:
    evaluate = subparsers.add_parser("evaluate", parents=[common], help="roll a trained run out in robosuite")
    evaluate.add_argument("run", type=Path, help="run directory written by zsbr train")
    evaluate.add_argument("--trials", type=int, default=100)
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument("--workers", type=int, default=1, help="rollout processes")
    evaluate.add_argument("--horizon", type=int, help="steps per rollout (default: the run's eval.horizon)")
    evaluate.add_argument("--checkpoint", help="a checkpoint file (default: RUN/checkpoints/last.pt)")
    evaluate.add_argument("--env-meta", help="JSON env_args file (default: the training episodes' env_meta)")
    evaluate.add_argument("--env-name", help="for runs trained on several envs: the env to evaluate in")
    evaluate.add_argument("--video", action="store_true", help="record the first --video-trials rollouts")
    evaluate.add_argument("--video-trials", type=int, default=3)
    evaluate.set_defaults(func=run_evaluate)

    compare = subparsers.add_parser("compare", parents=[common], help="side-by-side table of trained runs")
    compare.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    compare.add_argument("--eval", dest="eval_name", help="evaluation name (default: each run's latest)")
    compare.set_defaults(func=run_compare)


def run_evaluate(args) -> int:
    from zsbr.evaluate.rollout import EvalJobConfig, evaluate

    job = EvalJobConfig(
        run=str(args.run),
        trials=args.trials,
        seed=args.seed,
        workers=args.workers,
        horizon=args.horizon,
        checkpoint=args.checkpoint,
        env_meta=args.env_meta,
        env_name=args.env_name,
        video_trials=args.video_trials if args.video else 0,
    )
    report = evaluate(job)
    s = report["summary"]
    print(
        f"{args.run}: success {s['successes']}/{s['trials']} = {s['success_rate']:.1%} "
        f"(95% CI {s['ci95_low']:.1%}-{s['ci95_high']:.1%}) on {s['env_name']}, horizon {s['horizon']}, "
        f"checkpoint step {s['checkpoint_step']}; {s['env_steps_per_s']:.0f} env steps/s; "
        f"saved {args.run}/eval/{report['name']}.json"
    )
    if s["outcomes"]:
        print("  where the object ended: " + ", ".join(f"{name} {count}" for name, count in s["outcomes"].items()))
    return 0


def run_compare(args) -> int:
    from zsbr.evaluate.compare import compare

    print(compare(args.runs, args.eval_name))
    return 0
