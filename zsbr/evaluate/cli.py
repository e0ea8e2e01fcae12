"""`zsbr evaluate RUN`: success rate of a trained run in robosuite; `zsbr compare RUN...`: the table."""

from __future__ import annotations

from pathlib import Path

from zsbr.config import config_fields
from zsbr.evaluate.config import EvalJobConfig
from zsbr.flags import add_flags


def register(subparsers, common) -> None:
    evaluate = subparsers.add_parser("evaluate", parents=[common], help="roll a trained run out in robosuite")
    add_flags(evaluate, EvalJobConfig)
    evaluate.add_argument("--video", action="store_true", help="record the first --video-trials rollouts")
    evaluate.add_argument("--video-trials", type=int, default=3)
    evaluate.set_defaults(func=run_evaluate)

    compare = subparsers.add_parser("compare", parents=[common], help="side-by-side table of trained runs")
    compare.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    compare.add_argument("--eval", dest="eval_name", help="evaluation name (default: each run's latest)")
    compare.set_defaults(func=run_compare)


def run_evaluate(args) -> int:
    from zsbr.evaluate.rollout import evaluate

    job = EvalJobConfig(**config_fields(EvalJobConfig, args, video_trials=args.video_trials if args.video else 0))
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
