"""Training: ``loop`` (a run started or resumed, the training loop, its checkpoints and exact resume), ``compiled``
(the whole gradient step as one ``torch.compile``'d graph) and ``fitting`` (``fit``: the loop with the simulator as
its periodic evaluator, the one module where training meets ``mango_learn.evaluation``).

Nothing here is imported by the agents or by the evaluation; the run directory they share is ``mango_learn.run_files``.
"""
