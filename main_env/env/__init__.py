"""The environment layer: perception service, communication model, the ParallelEnv."""
