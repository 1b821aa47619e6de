"""The swarm-city simulator: procedural city, swarm flight plans, Embree ray casting.

Knows nothing of RL or of the on-disk format; it turns seeds into frames.
"""
