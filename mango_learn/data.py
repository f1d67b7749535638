"""The former home of the sampler, kept because docs/python.md showed ``from mango_learn.data import Sampler,
SamplerConfig`` before the learner was laid out in packages (issue 30): import from ``mango_learn.sampler`` (and
the batch types from ``mango_learn.batch``)."""

from mango_learn.batch import ActionScale, AgentDims, AgentLayout, Batch, BatchImages
from mango_learn.sampler import SAMPLER_ARRAYS, Sampler, SamplerConfig

__all__ = ["SAMPLER_ARRAYS", "ActionScale", "AgentDims", "AgentLayout", "Batch", "BatchImages", "Sampler",
           "SamplerConfig"]  # fmt: skip
