"""`zsbr generate TASK|mixed|demo` and `zsbr render FILE`: simulated datasets and their frames."""

from __future__ import annotations

from zsbr.config import config_fields, default_of
from zsbr.sim.demo import DEMO_EPISODES, generate_demo

DEFAULT_EPISODES = 100  # per task, for a task or `mixed`


def register(subparsers, common) -> None:
    from zsbr.sim.envs import SIM_TASKS
    from zsbr.sim.generate import GenerateConfig
    from zsbr.sim.render import RenderConfig

    def generate_default(name: str):
        return default_of(GenerateConfig, name)

    gen = subparsers.add_parser(
        "generate",
        parents=[common],
        help="scripted robosuite episodes (successes and failures) as a robomimic HDF5 file",
        description="TASK writes one file (--out FILE.hdf5); `mixed` writes one file per task into "
        "--out DIR; `demo` is mixed with the small default and last frames rendered at 256 px.",
    )
    gen.add_argument("task", choices=[*SIM_TASKS, "mixed", "demo"])
    gen.add_argument("--out", required=True, help="FILE.hdf5 for a task, a directory for mixed/demo")
    gen.add_argument(
        "--episodes", type=int, default=None, help=f"per task (default {DEFAULT_EPISODES}; demo {DEMO_EPISODES})"
    )
    gen.add_argument("--seed", type=int, default=generate_default("seed"))
    gen.add_argument("--workers", type=int, default=generate_default("workers"), help="parallel worker processes")
    gen.add_argument("--noise", type=float, default=generate_default("noise"), help="std of Gaussian action noise")
    gen.add_argument("--success-fraction", type=float, default=generate_default("success_fraction"))
    gen.add_argument("--valid-fraction", type=float, default=generate_default("valid_fraction"))
    gen.add_argument(
        "--camera-obs",
        action="append",
        default=[],
        metavar="CAMERA",
        help="also render CAMERA live into obs/CAMERA_image at every step (slow: ~100 ms a step)",
    )
    gen.add_argument("--camera-size", type=int, default=generate_default("camera_size"))
    gen.set_defaults(func=run_generate)

    ren = subparsers.add_parser(
        "render",
        parents=[common],
        help="render camera frames from the saved states of a robomimic file or a raw robosuite demo.hdf5",
    )
    ren.add_argument("path", metavar="FILE")
    cameras = default_of(RenderConfig, "cameras")
    ren.add_argument(
        "--camera", action="append", default=None, help=f"camera name (repeatable; default {' '.join(cameras)})"
    )
    ren.add_argument("--size", type=int, default=default_of(RenderConfig, "size"), help="square image size in pixels")
    ren.add_argument("--frames", default="last", help="last | all | stride:N | steps:I,J,...")
    ren.add_argument(
        "--assets",
        metavar="DIR",
        help="raw robosuite files: the robosuite/ folder of the version that recorded them, searched first "
        "for the meshes and textures the recorded model names",
    )
    ren.set_defaults(func=run_render)


def run_generate(args) -> int:
    from zsbr.sim.generate import GenerateConfig, generate, generate_mixed

    options = config_fields(
        GenerateConfig, args, exclude=("task", "episodes", "out"), camera_obs=tuple(args.camera_obs)
    )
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

    cameras = tuple(args.camera or default_of(RenderConfig, "cameras"))
    config = RenderConfig(args.path, cameras, args.size, args.frames, args.assets)
    print(render_file(config))
    return 0
