"""How other engines step swarm_perception_v0: Stable-Baselines3's VecEnv (``sb3``),
Ray RLlib's PettingZoo wrapper (``rllib``), BenchMARL's tasks (``benchmarl``, stepped
through TorchRL's own ``PettingZooWrapper``, which also takes the ParallelEnv as it is),
and the views of an observation they share (``views``: the one image downsampler, the
need map, the geometric rule's entries). Each engine's module imports that engine."""
