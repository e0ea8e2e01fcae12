"""`zsbr generate TASK|mixed|demo` and `zsbr render FILE`: simulated datasets and their frames."""

from __future__ import annotations

from zsbr.config import config_fields
from zsbr.flags import add_flags
from zsbr.sim.demo import DEMO_EPISODES, generate_demo

DEFAULT_EPISODES = 100  # per task, for a task or `mixed`


def register(subparsers, common) -> None:
    from zsbr.sim.envs import SIM_TASKS
    from zsbr.sim.generate import GenerateConfig
    from zsbr.sim.render import RenderConfig

    gen = subparsers.add_parser(
        "generate",
        parents=[common],
        help="scripted robosuite episodes (successes and failures) as a robomimic HDF5 file",
        description="TASK writes one file (--out FILE.hdf5); `mixed` writes one file per task into "
        "--out DIR; `demo` is mixed with the small default and last frames rendered at 256 px.",
    )
    # task, out and episodes mean more here than in one GenerateConfig (mixed and demo: a file per task)
    gen.add_argument("task", choices=[*SIM_TASKS, "mixed", "demo"])
    gen.add_argument("--out", required=True, help="FILE.hdf5 for a task, a directory for mixed/demo")
    gen.add_argument(
        "--episodes", type=int, default=None, help=f"per task (default {DEFAULT_EPISODES}; demo {DEMO_EPISODES})"
    )
    add_flags(
        gen,
        GenerateConfig,
        ("seed", "workers", "noise", "success_fraction", "valid_fraction", "camera_obs", "camera_size"),
    )
    gen.set_defaults(func=run_generate)

    ren = subparsers.add_parser(
        "render",
        parents=[common],
        help="render camera frames from the saved states of a robomimic file or a raw robosuite demo.hdf5",
    )
    add_flags(ren, RenderConfig)
    ren.set_defaults(func=run_render)


def run_generate(args) -> int:
    from zsbr.sim.generate import GenerateConfig, generate, generate_mixed

    options = config_fields(GenerateConfig, args, exclude=("task", "episodes", "out"))
    if args.task == "demo":
        print(generate_demo(args.out, args.episodes or DEMO_EPISODES, **options))
        return 0
    if args.task == "mixed":
        summaries = generate_mixed(args.out, args.episodes or DEFAULT_EPISODES, **options)
    else:
        summaries = [
            generate(
                GenerateConfig(task=args.task, episodes=args.episodes or DEFAULT_EPISODES, out=args.out, **options)
            )
        ]
    for summary in summaries:
        print(summary)
    return 0


def run_render(args) -> int:
    from zsbr.sim.render import RenderConfig, render_file

    print(render_file(RenderConfig(**config_fields(RenderConfig, args))))
    return 0
