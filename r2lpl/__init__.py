"""R²LPL: rollout-retrieval lifelong policy learning for driving planners."""
__version__ = "0.1.0"
