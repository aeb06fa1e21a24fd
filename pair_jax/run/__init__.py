"""The host side of a run: ``make_trainer`` with its pre-flight checks (``run.build``),
the loop (``run.loop.train``), its logs, checkpointing (``run.ckpt``: full and portable
checkpoints, the run lock, the loaders of the tools), processes and device checks, and
the memory estimate.
"""
