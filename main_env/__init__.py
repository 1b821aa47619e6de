"""main-env: a PettingZoo environment for learning whom to ask in a drone swarm.

The package is layered as in docs/architecture.md: ``sim`` renders a procedural city,
``data`` records and reads the six-drone dataset, and later layers build on them.
"""

__version__ = "0.1.0"
