"""mango_learn: goal-conditioned offline multi-agent RL baselines trained from Mango shards."""

__version__ = "0.1.0"
