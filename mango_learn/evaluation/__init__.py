"""Evaluation in the simulator: ``policy`` (a run's networks acting), ``multi_goal`` (OGBench's multi-goal protocol
and ``evaluate``, what ``mango-learn eval`` calls), ``env_pool`` (the simulators in worker processes, stepped in
lockstep) and ``manipulation`` (closed loop on held-out ManiSkill demonstrations).

It reads runs through ``mango_learn.run_files`` and imports no training code.
"""
