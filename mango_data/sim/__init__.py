"""Simulator-made data: datasets produced by running OGBench's (or ManiSkill's) simulator, in the source's own format.

- ``collect``: OGBench's collection procedures (navigate, stitch, explore) for the ant and point mazes, driven by a
  policy callable (observation batch → action batch); the ant's default is the shipped expert (``actor``).
- ``actor``: the ant expert's weights loaded at run time and its deterministic action (no learner imported).
- ``examples``: small example datasets (``mango-data example``); ``maniskill_example``: ManiSkill3's two-robot one.
- ``demo``: the embedded default job, an example simulated and converted into Mango shards.
- ``npz``: OGBench's ``.npz`` file, written whole or not at all.

Allowed imports: the format, conversion (``demo`` only) and shared helpers of ``mango_data``; never ``mango_learn``.
"""
