"""mango_learn: goal-conditioned offline multi-agent RL baselines trained from Mango shards."""

__version__ = "0.1.0"

from mango_learn import agents
from mango_learn.evaluate import evaluate
from mango_learn.policy import Policy, load_policy
from mango_learn.train import fit

__all__ = ["Policy", "__version__", "agents", "evaluate", "fit", "load_policy"]
