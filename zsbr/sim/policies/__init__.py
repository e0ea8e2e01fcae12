"""Scripted waypoint policies, one module per task; each exposes `make_policy(env, intent_success, rng, noise)`."""

from __future__ import annotations

import importlib


def make_policy(task, env, intent_success: bool, rng, noise: float):
    """The scripted policy of `task` (a zsbr.sim.envs.SimTask) for one episode."""
    module = importlib.import_module(f"zsbr.sim.policies.{task.policy}")
    return module.make_policy(env, intent_success, rng, noise)
