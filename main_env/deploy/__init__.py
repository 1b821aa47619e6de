"""Running MAIN as the paper intends: one process per drone, exchanging real messages."""

from main_env.deploy.swarm import SwarmConfig, run_swarm

__all__ = ["SwarmConfig", "run_swarm"]
