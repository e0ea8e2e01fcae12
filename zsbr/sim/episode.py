"""Run one scripted episode in the simulator and record it the way robomimic stores a demo.

Recording convention (robomimic's): `states[t]` and `obs[t]` are before `actions[t]`,
`next_obs[t]` and `rewards[t]` after it; `stages[name][t]` (zsbr/sim/stages.py, the task's
stages as the simulator reports them) describes `states[t]` too. After the policy finishes,
the arm idles (gripper open) until the success check has not changed for `SETTLE_STEPS` steps,
so the last stored state already shows the outcome: the check at `states[-1]` equals the label
`rewards[-1]`, and so does the success stage at the last step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from zsbr.sim.envs import SimTask
from zsbr.sim.policies import make_policy
from zsbr.sim.render import camera_image
from zsbr.sim.stages import task_stages

IDLE_ACTION = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
SETTLE_STEPS = 10
MAX_IDLE_STEPS = 200  # an object still rolling after this is reported as unsettled
IMAGE_SUFFIX = "_image"


@dataclass
class Episode:
    task: str
    index: int
    seed: int
    intent_success: bool
    success: bool
    model_file: str
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    obs: dict[str, np.ndarray] = field(repr=False)
    next_obs: dict[str, np.ndarray] = field(repr=False)
    stages: dict[str, np.ndarray] = field(default_factory=dict, repr=False)  # name -> (T,) bool, of states[t]
    settled: bool = True
    seconds: float = 0.0

    @property
    def num_samples(self) -> int:
        return len(self.actions)


def observe(env, cameras: tuple[str, ...], size: int) -> dict[str, np.ndarray]:
    """The observation of the current sim state, as a reader rebuilds it from `states`.

    robosuite's own step obs lag the state by one physics substep (no forward after the last
    integration); robomimic's datasets hold obs recomputed from the states. So: forward, then
    read every low-dim observable (`object` for object-state) and render each camera upright.
    """
    env.sim.forward()
    record = {}
    for key, value in env._get_observations(force_update=True).items():
        if key.endswith("proprio-state") or key.endswith(IMAGE_SUFFIX):
            continue  # proprio-state concatenates the robot0_* keys; cameras are rendered below
        record["object" if key == "object-state" else key] = np.asarray(value)
    for camera in cameras:
        record[f"{camera}{IMAGE_SUFFIX}"] = camera_image(env, camera, size)
    return record


def reseed(env, seed: np.random.SeedSequence) -> None:
    """Re-seed the env's generator in place: its placement samplers hold this same object."""
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state


def run_episode(
    env,
    task: SimTask,
    index: int,
    seed: int,
    intent_success: bool,
    noise: float,
    cameras: tuple[str, ...] = (),
    camera_size: int = 84,
) -> Episode:
    started = time.perf_counter()
    env_seed, policy_seed = np.random.SeedSequence([seed, index]).spawn(2)
    reseed(env, env_seed)
    env.reset()
    obs = observe(env, cameras, camera_size)
    model_file = env.sim.model.get_xml()
    policy = make_policy(task, env, intent_success, np.random.default_rng(policy_seed), noise)
    measure = task_stages(task.name)
    states, actions, rewards, observations, next_observations, stages = [], [], [], [], [], []
    idle = 0
    while True:
        action = policy.act()
        if action is None:
            action = IDLE_ACTION
            idle += 1
        states.append(env.sim.get_state().flatten())
        stages.append(measure(env))  # the state is forwarded: by observe() of the previous step
        env.step(action)
        next_obs = observe(env, cameras, camera_size)
        actions.append(action)
        rewards.append(float(env._check_success()))
        observations.append(obs)
        next_observations.append(next_obs)
        obs = next_obs
        settled = idle >= SETTLE_STEPS and len(set(rewards[-SETTLE_STEPS:])) == 1
        if settled or idle >= MAX_IDLE_STEPS:
            break
    dones = np.zeros(len(actions), dtype=np.int64)
    dones[-1] = 1
    return Episode(
        task=task.name,
        index=index,
        seed=seed,
        intent_success=intent_success,
        success=bool(rewards[-1]),
        model_file=model_file,
        states=np.array(states),
        actions=np.array(actions),
        rewards=np.array(rewards),
        dones=dones,
        obs={key: np.stack([o[key] for o in observations]) for key in observations[0]},
        next_obs={key: np.stack([o[key] for o in next_observations]) for key in next_observations[0]},
        stages={name: np.array([s[name] for s in stages], dtype=bool) for name in measure.names},
        settled=settled,
        seconds=time.perf_counter() - started,
    )
