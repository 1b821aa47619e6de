"""main-env: a PettingZoo environment for learning whom to ask in a drone swarm.

The package is layered as in docs/architecture.md: ``sim`` renders a procedural city,
``data`` records and reads the six-drone dataset, ``models`` holds MAIN and the paper's
baselines, ``learn`` trains and evaluates them, ``env`` is the PettingZoo environment
(entry point ``main_env.swarm_perception_v0``).
"""

__version__ = "0.1.0"

from main_env.threads import apply_default as _apply_thread_default  # noqa: E402

# Before anything imports torch: OpenMP reads its variables when torch loads it.
_apply_thread_default()


def _register() -> None:
    """Make ``pettingzoo.make("parallel", "main_env/SwarmPerception-v0")`` work, where the
    installed PettingZoo has a registry (1.25+); lazy: nothing heavy is imported here."""
    try:
        from pettingzoo import register
        from pettingzoo.env_registry.registration import aec_registry, parallel_registry
    except ImportError:
        return
    name = "main_env/SwarmPerception-v0"
    if name not in parallel_registry:
        register("parallel", name, "main_env.swarm_perception_v0:parallel_env")
    if name not in aec_registry:
        register("aec", name, "main_env.swarm_perception_v0:env")


_register()
