"""The trainers, composed from ``pair_jax.blocks``: ``PPOTrainer`` (a compiled call is
PPO iterations) and ``PhaseTrainer`` (a compiled call is a phase: online learner ->
augmentation -> offline step). ``trainers.parts.build(cfg, env)`` composes one from the
algorithm's named parts; users call ``pair_jax.run.make_trainer(cfg)``, which checks
the config and the runtime first.
"""
