"""The SAC ant expert behind ``mango-data collect``: ``ant`` (``online-ant-xy-v0``, the expert's evaluation there,
and ``Expert``, a trained actor that acts in it) and ``training`` (``mango-learn expert train``: the SAC loop, its
replay buffer, run directory and exact resume). ``mango_learn.agents.sac`` is its learner.

The names below are the expert's public functions (what ``mango-learn expert`` calls).
"""

from mango_learn.expert.ant import Expert, shipped_expert_path
from mango_learn.expert.training import ExpertConfig, parse_config, train_expert

__all__ = ["Expert", "ExpertConfig", "parse_config", "shipped_expert_path", "train_expert"]
