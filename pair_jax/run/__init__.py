"""The host side of a run: ``make_trainer`` with its pre-flight checks (``run.build``),
the loop (``run.loop.train``), its logs, checkpoints (full and portable), the run lock,
processes and device checks, and the memory estimate.
"""
