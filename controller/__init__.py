"""Pure computation: optimal control problems, backward sweeps, HIL-OC and its baselines."""
