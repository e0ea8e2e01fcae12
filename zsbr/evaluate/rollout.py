"""Seeded rollouts of a trained run in robosuite, in this process or in worker processes.

Trial i of an evaluation with seed s starts from the initial state drawn with a seed derived
from (s, i) and samples actions with the same seed, so results do not depend on how trials are
split across workers. Each worker builds its own env and policy from the checkpoint path.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from zsbr.errors import ZsbrError
from zsbr.evaluate.agent import Agent
from zsbr.evaluate.config import EvalJobConfig
from zsbr.evaluate.env import make_env, observation
from zsbr.evaluate.outcome import outcome_counts, trial_outcome
from zsbr.evaluate.stats import wilson_interval
from zsbr.sim.episode import IMAGE_SUFFIX, observe, reseed
from zsbr.sim.render import camera_image
from zsbr.train import checkpoint, run_dir

VIDEO_CAMERA = "agentview"
VIDEO_SIZE = 256
VIDEO_FPS = 20


def trial_seed(seed: int, trial: int) -> int:
    return int(np.random.SeedSequence([seed, trial]).generate_state(1)[0])


def policy_observation(env, obs_keys: tuple[str, ...], image_shapes: dict[str, tuple]) -> dict[str, np.ndarray]:
    """What the policy sees, as the datasets hold it: recomputed from the current state
    (zsbr.sim.episode.observe), not robosuite's step observations, which lag the state by one
    physics substep; plus each camera's upright frame at the trained size."""
    obs = observation(observe(env, (), 0), obs_keys)
    for camera, shape in image_shapes.items():
        obs[camera + IMAGE_SUFFIX] = camera_image(env, camera, shape[0])
    return obs


def rollout(env, agent: Agent, seed: int, horizon: int, frames: list | None = None) -> dict:
    """One episode; stops at the first successful step or at the horizon, and says where the
    task's object ended (zsbr.evaluate.outcome)."""
    reseed(env, seed)
    env.reset()
    agent.reset(seed)
    total_reward, success, steps = 0.0, False, 0
    while steps < horizon and not success:
        steps += 1
        _, reward, _, _ = env.step(agent.act(policy_observation(env, agent.obs_keys, agent.image_shapes)))
        total_reward += float(reward)
        if frames is not None:
            frames.append(env.sim.render(camera_name=VIDEO_CAMERA, width=VIDEO_SIZE, height=VIDEO_SIZE)[::-1])
        success = bool(env._check_success())
    return {"success": success, "steps": steps, "return": total_reward, "outcome": trial_outcome(env)}


class _Worker:
    """The env and policy of one process, built once."""

    def __init__(self, job: EvalJobConfig, env_meta: dict, horizon: int, video_dir: Path | None):
        import torch

        torch.set_num_threads(1)  # one observation per step: more threads only contend with the env
        ckpt = checkpoint.load(job.checkpoint_path)
        self.agent = Agent(ckpt)
        self.env = make_env(env_meta, offscreen=video_dir is not None or bool(self.agent.image_shapes))
        self.job, self.horizon, self.video_dir = job, horizon, video_dir

    def __call__(self, trial: int) -> dict:
        seed = trial_seed(self.job.seed, trial)
        frames = [] if self.video_dir is not None and trial < self.job.video_trials else None
        started = time.perf_counter()
        result = rollout(self.env, self.agent, seed, self.horizon, frames)
        result.update(trial=trial, seed=seed, wall_s=round(time.perf_counter() - started, 3))
        if frames:
            _write_video(self.video_dir / f"trial_{trial:03d}.mp4", frames)
        return result


_WORKER: _Worker | None = None


def _init_worker(*args) -> None:
    global _WORKER
    _WORKER = _Worker(*args)


def _run_trial(trial: int) -> dict:
    return _WORKER(trial)


def _write_video(path: Path, frames: list[np.ndarray]) -> None:
    import cv2

    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), VIDEO_FPS, (width, height))
    for frame in frames:
        writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
    writer.release()


def evaluate(job: EvalJobConfig, progress: bool = True) -> dict:
    """Run the trials and write eval/<name>.json in the run directory; returns its content."""
    run = Path(job.run)
    env_meta = job.resolved_env_meta()  # first: a run without an env is refused before any loading
    ckpt = checkpoint.load(job.checkpoint_path)
    horizon = job.horizon or ckpt.config.eval.horizon
    name = f"seed{job.seed}_trials{job.trials}_h{horizon}" + (f"_{Path(job.checkpoint).stem}" if job.checkpoint else "")
    eval_dir = run / run_dir.EVAL_DIR
    eval_dir.mkdir(exist_ok=True)
    video_dir = eval_dir / f"{name}_videos" if job.video_trials else None
    if video_dir:
        video_dir.mkdir(exist_ok=True)
    started = time.perf_counter()
    args = (job, env_meta, horizon, video_dir)
    bar = tqdm(total=job.trials, unit="trial", desc=f"evaluate {run.name}", disable=not progress)
    results = []
    if job.workers == 1:
        worker = _Worker(*args)
        for trial in range(job.trials):
            results.append(worker(trial))
            bar.update()
            bar.set_postfix(success=sum(r["success"] for r in results))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from concurrent.futures.process import BrokenProcessPool

        context = multiprocessing.get_context("spawn")  # robosuite/MuJoCo state must not be forked
        with ProcessPoolExecutor(job.workers, mp_context=context, initializer=_init_worker, initargs=args) as pool:
            futures = [pool.submit(_run_trial, trial) for trial in range(job.trials)]
            try:
                for future in as_completed(futures):
                    results.append(future.result())
                    bar.update()
            except BrokenProcessPool as exc:
                raise ZsbrError(f"evaluate {run}: a rollout worker died ({exc}); see its error above") from exc
    bar.close()
    results.sort(key=lambda r: r["trial"])
    seconds = time.perf_counter() - started
    successes = sum(r["success"] for r in results)
    low, high = wilson_interval(successes, job.trials)
    env_steps = sum(r["steps"] for r in results)
    summary = {
        "trials": job.trials,
        "successes": successes,
        "success_rate": successes / job.trials,
        "ci95_low": low,
        "ci95_high": high,
        "ci_method": "wilson",
        "horizon": horizon,
        "env_name": env_meta["env_name"],
        "checkpoint_step": ckpt.progress["step"],
        "env_steps": env_steps,
        "wall_s": round(seconds, 2),
        "env_steps_per_s": round(env_steps / seconds, 2),
        "outcomes": outcome_counts(results),
    }
    report = {"name": name, "config": asdict(job), "summary": summary, "trials": results}
    run_dir.write_json(eval_dir / f"{name}.json", report)
    return report
