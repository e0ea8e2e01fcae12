"""The generate job: scripted episodes of one task, in parallel worker processes, into one
robomimic HDF5 file; `generate_mixed` writes one file per task into a directory.

Each worker builds its own env once; episode i is seeded by (seed, i) alone, so a file is the
same whatever the number of workers.
"""

from __future__ import annotations

import json
import multiprocessing
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from zsbr.errors import ZsbrError
from zsbr.flags import option
from zsbr.sim import envs
from zsbr.sim.episode import Episode, run_episode
from zsbr.sim.hdf5_writer import RobomimicWriter

CONFIG_ATTR = "zsbr_generate_config"


@dataclass(frozen=True)
class GenerateConfig:
    task: str  # can_pick | nut_assembly | office
    episodes: int
    out: str  # the .hdf5 file to write
    seed: int = option(0, help="random seed: episode i is seeded by (seed, i) alone")
    workers: int = option(1, help="parallel worker processes")  # 1: in this process
    noise: float = option(0.02, help="std of Gaussian action noise")  # added to the arm's actions (action units)
    success_fraction: float = option(0.5, help="share of episodes scripted to succeed")
    valid_fraction: float = option(0.1, help="share of demos in mask/valid")
    camera_obs: tuple[str, ...] = option(
        (),
        metavar="CAMERA",
        help="also render CAMERA live into obs/CAMERA_image at every step (slow: ~100 ms a step)",
    )
    camera_size: int = option(84, help="size of the --camera-obs images in pixels")

    def __post_init__(self):
        envs.sim_task(self.task)
        checks = {
            "episodes must be at least 1": self.episodes >= 1,
            "workers must be at least 1": self.workers >= 1,
            "noise must be in [0, 0.5]": 0 <= self.noise <= 0.5,
            "success_fraction must be in [0, 1]": 0 <= self.success_fraction <= 1,
            "valid_fraction must be in [0, 0.5]": 0 <= self.valid_fraction <= 0.5,
            "camera_size must be in 16..1024": 16 <= self.camera_size <= 1024,
            "out must end in .hdf5": str(self.out).endswith(".hdf5"),
        }
        for message, ok in checks.items():
            if not ok:
                raise ZsbrError(f"generate config: {message} (got {self})")

    def intent_success(self, index: int) -> bool:
        """Interleaved: with 0.5, episodes 1, 3, 5, ... are scripted to succeed."""
        return int((index + 1) * self.success_fraction) > int(index * self.success_fraction)

    def env_args(self) -> dict:
        return envs.env_args(envs.sim_task(self.task), self.camera_obs, self.camera_size)

    def config_path(self) -> Path:
        return Path(self.out).with_suffix(".config.json")


@dataclass
class GenerateSummary:
    task: str
    out: str
    episodes: int = 0
    steps: int = 0
    intended_successes: int = 0
    intended_successes_succeeded: int = 0
    intended_failures: int = 0
    intended_failures_failed: int = 0
    unsettled: int = 0
    episode_seconds: float = 0.0
    wall_seconds: float = 0.0
    failed_attempts: list[int] = field(default_factory=list)

    def add(self, episode: Episode) -> None:
        self.episodes += 1
        self.steps += episode.num_samples
        self.episode_seconds += episode.seconds
        self.unsettled += not episode.settled
        if episode.intent_success:
            self.intended_successes += 1
            self.intended_successes_succeeded += episode.success
            if not episode.success:
                self.failed_attempts.append(episode.index)
        else:
            self.intended_failures += 1
            self.intended_failures_failed += not episode.success

    def __str__(self) -> str:
        def rate(hit: int, total: int) -> str:
            return f"{hit}/{total} ({100 * hit / total:.0f}%)" if total else "0/0"

        lines = [
            f"{self.task}: {self.episodes} episodes, {self.steps} steps -> {self.out}",
            f"  intended successes that succeeded: {rate(self.intended_successes_succeeded, self.intended_successes)}"
            + (f" (failed: demo_{', demo_'.join(map(str, self.failed_attempts))})" if self.failed_attempts else ""),
            f"  intended failures that failed:     {rate(self.intended_failures_failed, self.intended_failures)}",
            f"  seconds per episode: {self.episode_seconds / max(self.episodes, 1):.2f} (one process); "
            f"wall {self.wall_seconds:.1f} s",
        ]
        if self.unsettled:
            lines.append(f"  {self.unsettled} episodes still changing outcome when the idle limit ended them")
        return "\n".join(lines)


_worker: dict = {}


def build_env(config: GenerateConfig):
    """The env episodes are generated in (cameras are rendered by the recorder, not robosuite)."""
    env = envs.make_env(config.env_args(), seed=config.seed, offscreen=bool(config.camera_obs), camera_obs=False)
    envs.run_on_saved_model(env)
    return env


def _init_worker(config: GenerateConfig) -> None:
    _worker["config"] = config
    _worker["task"] = envs.sim_task(config.task)
    _worker["env"] = build_env(config)


def _run(index: int) -> Episode:
    config = _worker["config"]
    return run_episode(
        _worker["env"],
        _worker["task"],
        index,
        config.seed,
        config.intent_success(index),
        config.noise,
        config.camera_obs,
        config.camera_size,
    )


def _episodes(config: GenerateConfig):
    indices = range(config.episodes)
    # a worker process costs seconds to start (robosuite's import, its own env): never more of them
    # than episodes, and one episode is made in this process
    workers = min(config.workers, config.episodes)
    if workers == 1:
        _init_worker(config)
        try:
            yield from map(_run, indices)
        finally:
            _worker.pop("env").close()
        return
    # spawn, not fork: a forked MuJoCo/EGL context is not safe to share
    with multiprocessing.get_context("spawn").Pool(workers, _init_worker, (config,)) as pool:
        yield from pool.imap(_run, indices)


def generate(config: GenerateConfig, progress: bool = True) -> GenerateSummary:
    started = time.perf_counter()
    summary = GenerateSummary(config.task, str(config.out))
    attrs = {CONFIG_ATTR: json.dumps(asdict(config), sort_keys=True)}
    with RobomimicWriter(config.out, config.env_args(), config.valid_fraction, attrs) as writer:
        bar = tqdm(_episodes(config), total=config.episodes, desc=f"generate {config.task}", disable=not progress)
        for episode in bar:
            writer.add(episode)
            summary.add(episode)
            bar.set_postfix(ok=f"{summary.intended_successes_succeeded}/{summary.intended_successes}")
    config.config_path().write_text(json.dumps(asdict(config), indent=2, sort_keys=True) + "\n")
    summary.wall_seconds = time.perf_counter() - started
    return summary


def generate_mixed(out_dir: str | Path, episodes: int, **options) -> list[GenerateSummary]:
    """One file per simulated task, `<out_dir>/<task>.hdf5`, each with `episodes` episodes."""
    return [
        generate(GenerateConfig(task=name, episodes=episodes, out=str(Path(out_dir) / f"{name}.hdf5"), **options))
        for name in envs.SIM_TASKS
    ]
