"""pair_jax: PAIR (Phasic self-Imitative Reduction) and its baselines in JAX.

Learning only; environments come from ``envs_mjx`` through the GoalEnv contract.
"""

__version__ = "0.1.0"
