"""Evaluate trained policies in robosuite, and compare runs side by side.

env.py (rebuild the env from a dataset's env_args) -> agent.py (the policy with its RNN state) ->
rollout.py (seeded trials, optionally in worker processes) -> stats.py (confidence intervals);
compare.py reads run directories into the baselines table.
"""
