"""Communication policies for swarm_perception_v0: baselines, the SB3 adapter, PPO
training and the IoU-vs-bandwidth evaluation.

A policy maps one agent's observation (and the info of its last step) to request bits,
int64 (N-1,) in the environment's peer order; ``make_policy(name, env)`` builds one by
name (see ``POLICIES``).
"""
