"""Stacking: cube stacking on MJX (the module moved to ``envs_mjx.stacking.env``)."""

from envs_mjx.stacking.env import *  # noqa: F401,F403
