"""The SAC ant expert behind ``mango-data collect``: ``ant`` (``online-ant-xy-v0``, the expert's evaluation there,
and ``Expert``, a trained actor acting in it) and ``training`` (``mango-learn expert train``: the SAC loop, its
replay buffer, run directory and exact resume). ``mango_learn.agents.sac`` is its learner.
"""
