"""Every knob of a run, as frozen dataclasses with one-line docs, plus paper presets.

Shapes and loop lengths are static fields; nothing derived is written back into a
config (see the ``*_per_*`` helper functions). ``TrainConfig.validate()`` rejects
impossible settings before anything is compiled, naming the offending field.
The command line (``pair_jax.cli``) is generated from these classes by tyro, so
each field's docstring is its ``--help`` text.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

import envs_mjx


class ConfigError(ValueError):
    """An impossible or inconsistent configuration; the message names the field."""


@dataclass(frozen=True)
class NetworkConfig:
    """Goal-conditioned actor and critic networks."""

    policy_hidden: tuple[int, ...] = (400, 300)
    """hidden layer sizes of the policy MLP"""
    value_hidden: tuple[int, ...] = (400, 300)
    """hidden layer sizes of the value MLP (a separate network, as in the paper)"""
    activation: Literal["tanh", "relu", "silu"] = "tanh"
    """hidden-layer nonlinearity"""
    normalize_observations: bool = True
    """standardise observations with running mean / std (brax running_statistics)"""
    init_log_std: float = -0.5
    """initial log standard deviation of a Gaussian policy (continuous envs)"""


@dataclass(frozen=True)
class PPOConfig:
    """Proximal policy optimisation with GAE (paper Table 2 and the authors' code)."""

    num_envs: int = 1024
    """parallel environments (the paper's N_worker, scaled up)"""
    unroll_length: int = 16
    """env steps per environment per PPO iteration (batch = num_envs x unroll_length)"""
    num_minibatches: int = 32
    """minibatches per epoch (N_batch)"""
    num_epochs: int = 10
    """passes over each batch (N_epoch)"""
    learning_rate: float = 2.5e-4
    """Adam learning rate"""
    adam_eps: float = 1e-5
    """Adam epsilon"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_eps: float = 0.2
    """policy ratio clip range"""
    value_clip_eps: float = 0.2
    """value clip range (clipped value loss); 0 disables value clipping"""
    value_coef: float = 0.5
    """weight of the value loss"""
    entropy_coef: float = 0.01
    """weight of the entropy bonus"""
    max_grad_norm: float = 0.5
    """global-norm gradient clipping"""
    normalize_advantages: bool = True
    """standardise advantages within each minibatch"""
    intrinsic_alpha: float = 0.0
    """alpha of the value-difference intrinsic reward alpha*(V_s(s')-V_s(s)); 0 turns it off"""


@dataclass(frozen=True)
class RunConfig:
    """Where a run lives, how long it runs, how often it logs and checkpoints."""

    name: str = ""
    """run name; empty means '<env>-<algo>-s<seed>'. Same name = resume"""
    runs_dir: str = "runs"
    """parent directory of runs/<name>/"""
    seed: int = 0
    """random seed (params, env tasks, sampling)"""
    total_env_steps: int = 200_000
    """stop once this many env steps (samples) are spent"""
    iterations_per_call: int = 1
    """PPO iterations fused into one compiled call between logs / checkpoints"""
    checkpoint_every: int = 10
    """checkpoint every this many calls (and always at the end)"""
    keep_checkpoints: int = 3
    """orbax max_to_keep"""
    eval_episodes: int = 64
    """episodes (fresh tasks) for each evaluation"""
    eval_every: int = 10
    """evaluate every this many calls (and at the end); 0 disables"""
    progress: bool = True
    """print one line per call"""


@dataclass(frozen=True)
class TrainConfig:
    """A whole run: env, algorithm, networks, PPO and run settings."""

    env: str = "push"
    """environment name (envs_mjx.registry)"""
    algo: Literal["ppo"] = "ppo"
    """algorithm"""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO settings"""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """network settings"""
    run: RunConfig = field(default_factory=RunConfig)
    """run settings"""

    # ------------------------------------------------------------ derived values
    def run_name(self) -> str:
        """The run directory's name."""
        return self.run.name or f"{self.env}-{self.algo}-s{self.run.seed}"

    def validate(self) -> "TrainConfig":
        """Raises ConfigError naming the first impossible field; returns self."""
        if self.env not in envs_mjx.registry:
            raise ConfigError(
                f"env: unknown env {self.env!r}; known envs: {sorted(envs_mjx.registry)}"
            )
        p, r, n = self.ppo, self.run, self.network
        _positive(self, "ppo.num_envs", "ppo.unroll_length", "ppo.num_minibatches",
                  "ppo.num_epochs", "run.total_env_steps", "run.iterations_per_call",
                  "run.checkpoint_every", "run.keep_checkpoints")
        batch = p.num_envs * p.unroll_length
        if batch % p.num_minibatches:
            raise ConfigError(
                f"ppo.num_minibatches: batch num_envs x unroll_length = {p.num_envs} x "
                f"{p.unroll_length} = {batch} is not divisible by num_minibatches = "
                f"{p.num_minibatches}"
            )
        for name, lo, hi in [("ppo.gamma", 0.0, 1.0), ("ppo.gae_lambda", 0.0, 1.0)]:
            v = _get(self, name)
            if not lo <= v <= hi:
                raise ConfigError(f"{name}: {v} is outside [{lo}, {hi}]")
        for name in ["ppo.learning_rate", "ppo.clip_eps", "ppo.max_grad_norm"]:
            if not _get(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0, got {_get(self, name)}")
        for name in ["ppo.value_clip_eps", "ppo.value_coef", "ppo.entropy_coef",
                     "ppo.intrinsic_alpha", "run.eval_episodes", "run.eval_every"]:
            if _get(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {_get(self, name)}")
        if not n.policy_hidden or not n.value_hidden or min(n.policy_hidden + n.value_hidden) < 1:
            raise ConfigError("network.policy_hidden / value_hidden: need >= 1 layer of size >= 1")
        if "/" in self.run_name() or self.run_name() in (".", ".."):
            raise ConfigError(f"run.name: {self.run_name()!r} is not a valid directory name")
        del r
        return self

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready nested dict (stored in every checkpoint)."""
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        """Inverse of ``to_dict`` (lists become tuples)."""

        def build(klass, values):
            kwargs = {}
            for f in dataclasses.fields(klass):
                if f.name not in values:
                    continue
                v = values[f.name]
                sub = _SUBCONFIGS.get((klass, f.name))
                if sub is not None:
                    v = build(sub, v)
                elif isinstance(v, list):
                    v = tuple(v)
                kwargs[f.name] = v
            return klass(**kwargs)

        return build(cls, d)


_SUBCONFIGS = {
    (TrainConfig, "ppo"): PPOConfig,
    (TrainConfig, "network"): NetworkConfig,
    (TrainConfig, "run"): RunConfig,
}


def _get(cfg: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _positive(cfg: Any, *names: str) -> None:
    for name in names:
        v = _get(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{name}: must be a positive integer, got {v!r}")


def batch_size(cfg: TrainConfig) -> int:
    """Transitions per PPO iteration (num_envs x unroll_length)."""
    return cfg.ppo.num_envs * cfg.ppo.unroll_length


def minibatch_size(cfg: TrainConfig) -> int:
    """Transitions per PPO minibatch."""
    return batch_size(cfg) // cfg.ppo.num_minibatches


def replace(cfg: Any, **changes: Any) -> Any:
    """``dataclasses.replace`` that accepts dotted keys: replace(c, **{'ppo.num_envs': 8})."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    for head, sub in nested.items():
        flat[head] = replace(getattr(cfg, head), **sub)
    return dataclasses.replace(cfg, **flat)


# ----------------------------------------------------------------------- presets
def preset(env: str, scale: Literal["cpu", "gpu"] = "cpu") -> TrainConfig:
    """The paper's settings for ``env`` (Table 2, Appendix B.3).

    ``scale="gpu"`` keeps the paper's batch per PPO iteration (N_worker x N_steps)
    spread over many parallel envs; ``scale="cpu"`` is a small run that finishes in
    minutes on a laptop-class CPU with the same algorithmic settings.
    """
    if env not in _PRESETS:
        raise ConfigError(f"env: no preset for {env!r}; presets exist for {sorted(_PRESETS)}")
    return _PRESETS[env](scale)


def _push(scale: str) -> TrainConfig:
    # Paper: 4 workers x 4096 steps = 16384 transitions per PPO iteration, MLP 400-300.
    if scale == "gpu":
        ppo = PPOConfig(num_envs=1024, unroll_length=16, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=20_000_000, iterations_per_call=10, eval_episodes=1024)
    else:
        ppo = PPOConfig(num_envs=64, unroll_length=32, num_minibatches=8, num_epochs=4,
                        learning_rate=1e-3, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=200_000, iterations_per_call=4, eval_every=5)
    return TrainConfig(env="push", ppo=ppo, network=NetworkConfig(), run=run)


def _antmaze(scale: str) -> TrainConfig:
    # Paper: 64 workers x 4096 steps = 262144 transitions per PPO iteration, MLP 256-256,
    # Gaussian policy with state-independent log-std.
    net = NetworkConfig(policy_hidden=(256, 256), value_hidden=(256, 256))
    if scale == "gpu":
        ppo = PPOConfig(num_envs=4096, unroll_length=64, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=200_000_000, iterations_per_call=4, eval_episodes=1024)
    else:
        ppo = PPOConfig(num_envs=16, unroll_length=64, num_minibatches=4, num_epochs=4,
                        intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=20_480, iterations_per_call=2, eval_every=5,
                        eval_episodes=8)
    return TrainConfig(env="antmaze", ppo=ppo, network=net, run=run)


_PRESETS = {"push": _push, "antmaze": _antmaze}


def register_preset(env: str, fn) -> None:
    """Adds a preset builder ``fn(scale) -> TrainConfig`` for ``env``."""
    _PRESETS[env] = fn
