"""Every knob of a run, as frozen dataclasses with one-line docs, and their static checks.

Over 500 lines on purpose: every field of the CLI with its ``--help`` text in one file.

``TrainConfig`` holds the env, the algorithm (``pair_jax.algorithms``), PPO, networks,
run settings and ``pair``: the PAIR building blocks (N_online, the episode stores,
relabeling, task reduction with its CEM, the offline BC phase and the SL loss that
SIL / SIR join to PPO's). The paper's presets are ``pair_jax.presets``.

Shapes and loop lengths are static fields; nothing derived is written back into a
config (see the ``*_per_*`` helper functions). ``TrainConfig.validate()`` rejects
impossible settings before anything is compiled, naming the offending field.
The command line (``pair_jax.cli``) is generated from these classes by tyro, so
each field's docstring is its ``--help`` text.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import json
import os
import sys
from dataclasses import dataclass, field
from operator import attrgetter
from typing import Any, Literal

import envs_mjx
from pair_jax import algorithms, sweep
from pair_jax.env_options import env_overrides
from pair_jax.errors import ConfigError

SWEPT = "pair_jax.swept"
"""field metadata key of a sweepable field; its value the field's place in
``pair_jax.hyper.Hyper`` (``""``: its path without ``pair.``)"""


def swept(default: Any, place: str = "") -> Any:
    """A sweepable field (``run.sweep``): a scalar the compiled step reads by arithmetic
    alone (it sizes no array, sets no loop length, switches nothing), carried in
    ``pair_jax.hyper.Hyper`` at ``place`` (default: the field's path without ``pair.``).
    Its attribute docstring is its ``--help`` and its entry in ``SWEEPABLE``: this is the
    one place a setting is declared sweepable."""
    return field(default=default, metadata={SWEPT: place})


@dataclass(frozen=True)
class CurriculumConfig:
    """Curriculum over the number of cubes to stack (defaults: the paper's rule)."""

    enabled: bool = False
    """train with the curriculum: env resets draw their level from its probabilities
    (the stacking preset turns it on)"""
    n_levels: int = 6
    """number of levels (the stacking env's n_cubes)"""
    variant: Literal["paper", "code"] = "paper"
    """advancement rule: the paper's (mean success) or the authors' code (mean and per-level)"""
    current_prob: float = swept(0.7)
    """probability of the current level; the other levels share the rest uniformly"""
    advance_threshold: float = swept(0.6)
    """mean success that advances the level (paper: reaches it; code: exceeds it)"""
    offline_threshold: float = swept(0.5)
    """on advancing, raise switch_offline if success at the new level is below this"""
    window: int = 1000
    """episodes (all levels) in the mean-success window"""
    level_window: int = 500
    """episodes per level in the per-level windows"""
    level_threshold_cap: float = swept(0.8)
    """code variant: cap of the per-level threshold min(cap, 1 - 1 / (n_levels + 1 - n))"""
    min_episodes: int = 1000
    """episodes the all-level window must hold before the level may advance"""
    min_level_episodes: int = 1
    """code variant: episodes at the current level needed before it may advance"""
    clear_on_advance: bool = True
    """empty the all-level window when the level advances (the code keeps its deque)"""
    start_level: int = 1
    """level to start from"""
    cl_ratio_step: float = 0.25
    """with the stacking env's cl_ratio > 0 (its task_params then end with it): the
    schedule to 0; while cl_ratio > 0 the level stays at 1 (the authors' rule) and when
    the rule would advance, cl_ratio drops by this step instead (windows emptied)"""

    def validate(self) -> None:
        """Raises ``ValueError`` naming the first impossible field."""
        if self.n_levels < 1:
            raise ValueError("CurriculumConfig.n_levels must be >= 1")
        if self.variant not in ("paper", "code"):
            raise ValueError(
                f"CurriculumConfig.variant must be 'paper' or 'code', got {self.variant!r}"
            )
        if not 0.0 < self.current_prob <= 1.0:
            raise ValueError("CurriculumConfig.current_prob must be in (0, 1]")
        if self.window < 1 or self.level_window < 1:
            raise ValueError("CurriculumConfig.window and level_window must be >= 1")
        if not 1 <= self.min_episodes <= self.window:
            raise ValueError("CurriculumConfig.min_episodes must be in 1..window")
        if not 1 <= self.min_level_episodes <= self.level_window:
            raise ValueError("CurriculumConfig.min_level_episodes must be in 1..level_window")
        if not 1 <= self.start_level <= self.n_levels:
            raise ValueError("CurriculumConfig.start_level must be in 1..n_levels")
        if not 0.0 <= self.cl_ratio_step <= 1.0:
            raise ValueError("CurriculumConfig.cl_ratio_step must be in [0, 1]")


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
    log_std_bounds: tuple[float, float] | None = None
    """(min, max) a Gaussian policy's log-std is clamped to wherever it is used (the
    authors' MLP policy: clamp(-5, 0) in its action units); None: no clamp"""
    kind: Literal["mlp", "tokens"] = "mlp"
    """'mlp' on the flat observation, or 'tokens': the object-token transformer
    (pair_jax.nets.token_net) on the env's object_tokens (stacking)"""
    token_width: int = 64
    """tokens: embedding and attention width"""
    token_blocks: int = 2
    """tokens: self-attention blocks"""
    token_heads: int = 1
    """tokens: attention heads (must divide token_width)"""
    token_pooling: Literal["masked_mean", "mean"] = "masked_mean"
    """tokens: mean over present objects, or over every slot (the authors' code)"""
    token_robot: Literal["concat", "token"] = "concat"
    """tokens: robot features joined to each object token (the authors' code), or a
    robot token of its own"""
    token_ffn_residual: bool = True
    """tokens: residual around each block's feed-forward layer (transformer; the
    authors' code has none)"""
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    """mlp: dtype of the MLPs' matmuls (params, outputs and Adam stay float32)"""

    def validate(self, where: str = "network") -> None:
        bounds = self.log_std_bounds
        if bounds is not None and not (len(bounds) == 2 and bounds[0] < bounds[1]):
            raise ConfigError(f"{where}.log_std_bounds: must be (min, max) with min < max, or "
                              f"None, got {bounds!r}")
        if self.kind not in ("mlp", "tokens"):
            raise ConfigError(f"{where}.kind: must be 'mlp' or 'tokens', got {self.kind!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"{where}.compute_dtype: must be 'float32' or 'bfloat16', got "
                              f"{self.compute_dtype!r}")
        if self.kind == "mlp":
            hidden = self.policy_hidden + self.value_hidden
            if not self.policy_hidden or not self.value_hidden or min(hidden) < 1:
                raise ConfigError(f"{where}.policy_hidden / value_hidden: need >= 1 layer of "
                                  "size >= 1")
            return
        _positive(self, "token_width", "token_blocks", "token_heads", where=where)
        if self.token_width % self.token_heads:
            raise ConfigError(f"{where}.token_heads: {self.token_heads} does not divide "
                              f"{where}.token_width = {self.token_width}")
        _one_of(self, "token_pooling", ("masked_mean", "mean"), where)
        _one_of(self, "token_robot", ("concat", "token"), where)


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
    learning_rate: float = swept(2.5e-4)
    """Adam learning rate"""
    adam_eps: float = swept(1e-5)
    """Adam epsilon"""
    gamma: float = swept(0.99)
    """discount factor"""
    gae_lambda: float = swept(0.95)
    """GAE lambda"""
    clip_eps: float = swept(0.2)
    """policy ratio clip range"""
    value_clip_eps: float = swept(0.2)
    """value clip range (clipped value loss); 0 disables value clipping"""
    value_coef: float = swept(0.5)
    """weight of the value loss"""
    entropy_coef: float = swept(0.01)
    """weight of the entropy bonus"""
    entropy_reduction: Literal["sum", "mean"] = "sum"
    """a Gaussian policy's entropy in the bonus: summed over action dimensions, or their
    mean (the authors' ``Normal(...).entropy().mean()``: 1/action_dims of the sum);
    discrete heads always sum over heads (as the authors')"""
    max_grad_norm: float = swept(0.5)
    """global-norm gradient clipping"""
    normalize_advantages: bool = True
    """standardise the PPO advantages (over advantage_norm_scope)"""
    advantage_norm_scope: Literal["batch", "minibatch"] = "batch"
    """standardise over the whole batch of an iteration (the authors' code) or within each
    minibatch (brax's, this project's earlier default)"""
    intrinsic_alpha: float = swept(0.0)
    """alpha of the value-difference intrinsic reward alpha*(V_s(s')-V_s(s)); 0 turns it off"""
    intrinsic_zero_at_episode_end: bool = False
    """no intrinsic reward on an episode's last step (the authors' code; the paper: False)"""
    flatten_adam: bool = False
    """one Adam update on all parameters raveled into one vector (optax.flatten)"""
    fuse_policy_value: bool = False
    """mlp: the policy's and critic's first layers as one matmul in the PPO loss"""
    minibatch_gather: Literal["epoch", "minibatch"] = "epoch"
    """'epoch': gather the whole shuffled batch once per epoch, then split it; 'minibatch':
    split the shuffled index and gather each minibatch in its own step"""


# ------------------------------------------------------------- PAIR building blocks
COMPOSITIONS = ("product", "min")
"""how task reduction combines V(s0, sB) and V(sB, g)"""
RELABEL_STRATEGIES = ("final", "random")
"""which reached state becomes a relabeled episode's goal"""


@dataclass(frozen=True)
class StoreConfig:
    """Static capacities (in whole episodes) of the episode stores."""

    demo_capacity: int = 4096
    """episodes in the demonstration dataset (successes, relabeled, reduced); the newest
    overwrite the oldest"""
    failure_capacity: int = 1024
    """failed online episodes kept (the latest) for relabeling and task reduction"""

    def validate(self, where: str = "stores") -> None:
        _positive(self, "demo_capacity", "failure_capacity", where=where)


@dataclass(frozen=True)
class RelabelConfig:
    """Hindsight goal relabeling of failed episodes (paper Eq. 3)."""

    enabled: bool = True
    """relabel failed episodes (for the algorithms that relabel)"""
    strategy: Literal["final", "random"] = "final"
    """which reached state becomes the new goal: the last step's or a random step's"""

    def validate(self, where: str = "relabel") -> None:
        _one_of(self, "strategy", RELABEL_STRATEGIES, where)


@dataclass(frozen=True)
class CEMConfig:
    """Cross-entropy maximisation over the sub-goal box."""

    population: int = 1024
    """candidates scored per iteration"""
    elite_frac: float = 0.1
    """fraction of the population that refits the sampling Gaussian"""
    iterations: int = 1
    """CEM iterations; 1 with init_std=None is the authors' uniform random shooting"""
    init_std: float | None = swept(None, place="cem_init_std")
    """None: first population uniform over the box; else Gaussian at the box centre with
    this std as a fraction of the box width"""

    def validate(self, where: str = "cem") -> None:
        _positive(self, "population", "iterations", where=where)
        if not 0.0 < self.elite_frac <= 1.0:
            raise ConfigError(f"{where}.elite_frac: must be in (0, 1], got {self.elite_frac}")
        if self.init_std is not None and not self.init_std > 0:
            raise ConfigError(f"{where}.init_std: must be > 0 or None, got {self.init_std}")


@dataclass(frozen=True)
class ReductionConfig:
    """Task reduction (paper Eq. 4): sub-goal search and two-segment execution."""

    enabled: bool = True
    """reduce failed tasks (for the algorithms that reduce); the Push preset turns it off"""
    composition: Literal["product", "min"] = "product"
    """how V(s0, sB) and V(sB, g) combine: 'product' (paper) or 'min' (authors' code)"""
    cem: CEMConfig = field(default_factory=CEMConfig)
    """the sub-goal search"""
    horizon: int | None = None
    """env steps for both segments together; None (or the env's episode_length) only"""
    chunk: int = 0
    """failed tasks searched and executed at once (bounds memory); 0 = all at once"""
    deterministic: bool = False
    """execute the policy's mode instead of sampling it"""
    min_level: int = 1
    """reduce only failed tasks of level (env.snapshot_level) >= this; no levels: all"""

    def validate(self, where: str = "reduction") -> None:
        _one_of(self, "composition", COMPOSITIONS, where)
        if not isinstance(self.min_level, int) or self.min_level < 1:
            raise ConfigError(f"{where}.min_level: must be an integer >= 1, "
                              f"got {self.min_level!r}")
        if self.horizon is not None and (not isinstance(self.horizon, int) or self.horizon < 1):
            raise ConfigError(f"{where}.horizon: must be a positive integer or None, "
                              f"got {self.horizon!r}")
        if not isinstance(self.chunk, int) or self.chunk < 0:
            raise ConfigError(f"{where}.chunk: must be an integer >= 0, got {self.chunk!r}")
        self.cem.validate(f"{where}.cem")


@dataclass(frozen=True)
class BCConfig:
    """Advantage-weighted behaviour cloning of the offline phase (own Adam state)."""

    beta: float = swept(1.0)
    """temperature of the weight exp((R - V) / beta)"""
    weight_clip: float | None = swept(None)
    """upper bound on the weight; None = no clip (the authors' code)"""
    ent_coef: float = swept(0.01)
    """entropy bonus coefficient in the BC loss"""
    log_prob_floor: float | None = swept(-14.0)
    """log pi(a|s,g) is floored here before weighting (the authors' stacking config:
    -4 x 3.5, for 4 heads of 21 bins); None: no floor (their PAIR's default, -inf)"""
    epochs: int = 10
    """passes over the dataset per offline phase (M_epoch)"""
    batch_size: int = 64
    """transitions per BC minibatch (m)"""
    learning_rate: float = swept(2.5e-4)
    """Adam learning rate of the offline phase"""
    adam_eps: float = 1e-5
    """Adam epsilon of the offline phase"""
    max_grad_norm: float | None = swept(0.5)
    """global-norm gradient clipping of the offline phase; None: no clipping (the
    authors' train_from_dataset only measures the norm)"""
    unroll: int = 1
    """BC steps per trip of the offline phase's loop: the same steps in the same order,
    fewer loop trips (a GPU waits for the loop's test each trip; AntMaze's GPU preset: 8)"""

    def validate(self, where: str = "bc") -> None:
        _positive(self, "batch_size", "unroll", where=where)
        if not isinstance(self.epochs, int) or self.epochs < 0:
            raise ConfigError(f"{where}.epochs: must be an integer >= 0, got {self.epochs!r}")
        for name in ("beta", "learning_rate", "max_grad_norm"):
            value = getattr(self, name)
            if not (value is None and name == "max_grad_norm") and not value > 0:
                raise ConfigError(f"{where}.{name}: must be > 0, got {value}")
        if self.weight_clip is not None and not self.weight_clip > 0:
            raise ConfigError(f"{where}.weight_clip: must be > 0 or None, got {self.weight_clip}")
        if self.ent_coef < 0:
            raise ConfigError(f"{where}.ent_coef: must be >= 0, got {self.ent_coef}")


@dataclass(frozen=True)
class AWACConfig:
    """Phasic AWAC (Nair et al., 2020; paper Sec. 6.1, B.2.1): actor, twin Q critics with
    Polyak-averaged targets; AWAC updates online (replay buffer) and offline (dataset)."""

    online_steps: int = 200 * 1024
    """N_online of phasic AWAC: samples per online phase (B.2.1: 200k); a multiple of
    ppo.num_envs x pair.awac.unroll_length"""
    unroll_length: int = 8
    """env steps per env in each collection round (the batch is ppo.num_envs x this)"""
    updates_per_iteration: int = 128
    """AWAC gradient steps on replay minibatches after each collection round"""
    offline_updates: int = 5000
    """AWAC gradient steps of each offline phase, minibatches drawn uniformly from the
    dataset"""
    batch_size: int = 1024
    """transitions per AWAC gradient step"""
    replay_capacity: int = 1_000_000
    """online transitions kept in the replay buffer (a ring)"""
    actor_lr: float = swept(3e-4)
    """Adam learning rate of the actor"""
    critic_lr: float = swept(3e-4)
    """Adam learning rate of the twin Q critics"""
    max_grad_norm: float = 10.0
    """global-norm gradient clipping (actor and critics apart)"""
    tau: float = swept(0.005)
    """Polyak rate of the target critics"""
    temperature: float = swept(1.0)
    """lambda of the actor's weight exp(A(s, a) / lambda)"""
    normalize_weights: bool = True
    """weights as a softmax over the minibatch times its size (the reference code) instead
    of raw exp(A / lambda)"""
    weight_clip: float | None = swept(None)
    """upper bound on the actor's weight; None = no clip"""
    num_action_samples: int = 16
    """policy samples estimating E_pi Q where the joint actions are too many to enumerate
    (continuous actions, or more than 256 joint discrete ones)"""

    def validate(self, where: str = "awac") -> None:
        _positive(self, "online_steps", "unroll_length", "updates_per_iteration",
                  "batch_size", "replay_capacity", "num_action_samples", where=where)
        if not isinstance(self.offline_updates, int) or self.offline_updates < 0:
            raise ConfigError(f"{where}.offline_updates: must be an integer >= 0, "
                              f"got {self.offline_updates!r}")
        for name in ("actor_lr", "critic_lr", "max_grad_norm", "temperature"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.tau <= 1.0:
            raise ConfigError(f"{where}.tau: must be in (0, 1], got {self.tau}")
        if self.weight_clip is not None and not self.weight_clip > 0:
            raise ConfigError(f"{where}.weight_clip: must be > 0 or None, got {self.weight_clip}")


@dataclass(frozen=True)
class DTConfig:
    """Phasic decision transformer (Chen et al., 2021; paper B.3): a GPT over (return-to-go,
    state, action) tokens of the last ``context`` steps; its policy acts and PPO trains it
    online, supervised learning on the dataset offline (epochs, batch, Adam of pair.bc)."""

    context: int = 5
    """steps of history the transformer conditions on (the paper: 5)"""
    embed: int = 128
    """token width of the transformer"""
    layers: int = 3
    """transformer blocks (causal self-attention + MLP, pre-LayerNorm, no dropout)"""
    heads: int = 1
    """attention heads"""
    extractor_hidden: tuple[int, ...] = (300, 300)
    """MLP feature extractor of each step's observation (the paper's Push: 300-300)"""
    shared: bool = True
    """one transformer (extractor and trunk) with the policy and value heads, as the paper
    settles on; False: separate policy and value transformers"""
    target_return: float = 1.0
    """return-to-go an episode starts conditioned on (0/1 reward: 1 = reach the goal)"""

    def validate(self, where: str = "dt") -> None:
        _positive(self, "context", "embed", "layers", "heads", where=where)
        if self.embed % self.heads:
            raise ConfigError(f"{where}.heads: {self.heads} does not divide "
                              f"{where}.embed = {self.embed}")
        if not self.extractor_hidden or min(self.extractor_hidden) < 1:
            raise ConfigError(f"{where}.extractor_hidden: need >= 1 layer of size >= 1")


@dataclass(frozen=True)
class WarmStartConfig:
    """A warm-start dataset (paper Sec. 6.1, B.2.1): a uniformly random policy's successful
    episodes plus its failures relabeled to reached goals; the run starts with an offline
    phase on it, then alternates online and offline phases as usual."""

    enabled: bool = False
    """build the dataset and run one offline phase on it before the first online phase"""
    transitions: int | None = None
    """dataset size in env steps (whole episodes up to it); None: B.2.1's 15k for
    phasic_awac, 55k otherwise (phasic_dt)"""
    num_envs: int = 1024
    """parallel envs the random policy collects with"""
    unroll_length: int = 50
    """env steps per env in each collection round"""
    max_rounds: int = 1000
    """collection rounds at most (the dataset stays smaller if they do not fill it)"""
    count_samples: bool = False
    """count the random policy's env steps in the sample budget (the paper prepares the
    dataset in advance: False)"""

    def validate(self, where: str = "warm_start") -> None:
        _positive(self, "num_envs", "unroll_length", "max_rounds", where=where)
        if self.transitions is not None:
            _positive(self, "transitions", where=where)


@dataclass(frozen=True)
class PAIRConfig:
    """Phases, episode stores, relabeling, task reduction, BC and the joint SL loss
    (every algorithm but ppo; ``pair_jax.algorithms`` says which parts each uses)."""

    online_steps: int = 10 * 2**14
    """N_online: env steps of the online phase (a multiple of the PPO batch); with
    online_adaptive, the most an online phase runs"""
    online_adaptive: bool = False
    """end the online phase as soon as the curriculum raises switch_offline (the paper's
    adaptive N_online on stacking; needs curriculum.enabled; phasic algorithms only)"""
    keep_dataset: bool = False
    """keep the dataset across phases (a ring buffer) instead of rebuilding it each phase"""
    offline_start_level: int = 1
    """no augmentation (relabeling, reduction) and no offline phase until the curriculum's
    level is at least this (authors' stacking: 2, their pair.py lines 123-128 and 150-154);
    1, or an env without a curriculum: from the first phase"""
    sl_coef: float = swept(0.1)
    """c_SL: weight of the SL loss joined to PPO's loss (sil, sir)"""
    sl_value_coef: float = swept(0.01)
    """weight of SIL's value loss 0.5 max(R - V_s, 0)^2 on demonstrations (sil, sir)"""
    self_success_ratio: float | None = None
    """keep floor(this x reduction episodes) online successes in the dataset (all when it
    holds no reduction episode), drawn without replacement (authors' stacking: 0.1;
    algorithms that reduce); None keeps all"""
    stores: StoreConfig = field(default_factory=StoreConfig)
    """dataset and failure buffer capacities"""
    relabel: RelabelConfig = field(default_factory=RelabelConfig)
    """goal relabeling"""
    reduction: ReductionConfig = field(default_factory=ReductionConfig)
    """task reduction"""
    bc: BCConfig = field(default_factory=BCConfig)
    """offline phase (advantage-weighted BC; phasic_dt's supervised learning too)"""
    awac: AWACConfig = field(default_factory=AWACConfig)
    """phasic AWAC (algo phasic_awac)"""
    dt: DTConfig = field(default_factory=DTConfig)
    """phasic decision transformer (algo phasic_dt)"""
    warm_start: WarmStartConfig = field(default_factory=WarmStartConfig)
    """warm-start dataset of a random policy's successes and relabeled failures"""

    def validate(self, where: str = "pair") -> None:
        _positive(self, "online_steps", where=where)
        for name in ("sl_coef", "sl_value_coef"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{where}.{name}: must be >= 0, got {getattr(self, name)}")
        if not (isinstance(self.offline_start_level, int) and self.offline_start_level >= 1):
            raise ConfigError(f"{where}.offline_start_level: must be an integer >= 1, "
                              f"got {self.offline_start_level!r}")
        ratio = self.self_success_ratio
        if ratio is not None and not (isinstance(ratio, (int, float)) and ratio >= 0):
            raise ConfigError(f"{where}.self_success_ratio: must be >= 0 or None, got {ratio!r}")
        self.stores.validate(f"{where}.stores")
        self.relabel.validate(f"{where}.relabel")
        self.reduction.validate(f"{where}.reduction")
        self.bc.validate(f"{where}.bc")
        self.awac.validate(f"{where}.awac")
        self.dt.validate(f"{where}.dt")
        self.warm_start.validate(f"{where}.warm_start")
        chunk = self.reduction.chunk
        if chunk and self.stores.failure_capacity % chunk:
            raise ConfigError(
                f"{where}.reduction.chunk: {chunk} does not divide "
                f"{where}.stores.failure_capacity = {self.stores.failure_capacity}"
            )


@dataclass(frozen=True)
class RunConfig:
    """Where a run lives, how long it runs, how often it logs and checkpoints."""

    name: str = ""
    """run name; empty means '<env>-<algo>-s<seed>'. Same name = resume"""
    runs_dir: str = "runs"
    """parent directory of runs/<name>/"""
    seed: int = 0
    """random seed (params, env tasks, sampling)"""
    num_seeds: int = 1
    """independent seeds seed, seed+1, ... trained together in one compiled program (a
    leading vmap axis of the whole state); metrics get a 'seed' column"""
    sweep: tuple[str, ...] = ()
    """hyperparameter variants trained in the same compiled program, as FIELD=v1,v2,...
    entries (SWEEPABLE: scalars that change no shape); the variants are
    the grid of the entries' values, each with every seed; metrics get a 'variant' column
    and the fields' values"""
    total_env_steps: int = 200_000
    """stop once this many env steps (samples) are spent"""
    iterations_per_call: int = 1
    """PPO iterations fused into one compiled call between logs / checkpoints (phasic
    algorithms: a call is one whole phase)"""
    checkpoint_every: int = 10
    """checkpoint every this many calls (and always at the end)"""
    keep_checkpoints: int = 3
    """orbax max_to_keep"""
    export_every: int = 0
    """write the portable checkpoint runs/<name>/<name>.pair (one small file, see
    pair_jax.run.ckpt.portable) every this many calls and at the end; 0 = off"""
    resume_from: str = ""
    """a portable checkpoint (.pair file) to continue from, on any machine: fresh env
    tasks, counters and metrics.csv continue; a checkpoint in the run directory wins"""
    init_from: str = ""
    """start a new run from another run's networks (a .pair file or a run directory):
    parameters only, fresh optimiser, counters at 0; resume_from and a checkpoint win"""
    eval_episodes: int = 64
    """episodes (fresh tasks) for each evaluation"""
    eval_every: int = 10
    """evaluate every this many calls (and at the end); 0 disables"""
    progress: bool = True
    """print one line per call"""
    memory_limit_gb: float = 0.0
    """device memory (GiB) the config's memory estimate must fit in; 0 = the device's own
    limit where JAX reports one (GPU), else no check"""


@dataclass(frozen=True)
class ParallelConfig:
    """Data parallelism: a mesh whose 'data' axis spans devices (and processes)."""

    num_devices: int = 0
    """devices on the data axis (the first N of jax.devices()); 0 = every visible device"""
    distributed: bool = False
    """start JAX's multi-process runtime (jax.distributed.initialize); also on when
    coordinator_address or $JAX_COORDINATOR_ADDRESS is set"""
    coordinator_address: str = ""
    """host:port of process 0; '' = $JAX_COORDINATOR_ADDRESS or JAX's cluster detection"""
    num_processes: int = 0
    """processes of the run; 0 = $JAX_NUM_PROCESSES or JAX's cluster detection"""
    process_id: int = -1
    """this process's index; -1 = $JAX_PROCESS_ID or JAX's cluster detection"""


@dataclass(frozen=True)
class TrainConfig:
    """A whole run: env, algorithm, networks, PPO and run settings."""

    env: str = "push"
    """environment name (envs_mjx.registry)"""
    env_options: tuple[str, ...] = ()
    """env config overrides as KEY=VALUE, typed by the env's config class (e.g.
    n_cubes=2 variant=arm rest_check=simulate)"""
    algo: str = "pair"
    """algorithm, a name of pair_jax.algorithms.ALGORITHMS (checked by validate, so an
    algorithm registered at run time is one too): pair (the default) and its ablations
    pair_no_rint, pair_no_reduction, pair_no_relabel; ppo; sil / sir (SL joined to PPO);
    gcsl (phasic SL, no RL) and gcsl_buffer (dataset kept across phases); phasic_awac /
    phasic_dt (offline-RL variants of PAIR's SL phase, Sec. 6.1)"""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO settings"""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """network settings"""
    run: RunConfig = field(default_factory=RunConfig)
    """run settings"""
    pair: PAIRConfig = field(default_factory=PAIRConfig)
    """PAIR and baseline settings (unused by --algo ppo)"""
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    """curriculum over task levels (stacking: cubes to stack); resets follow its probabilities"""
    parallel: ParallelConfig = field(default_factory=ParallelConfig)
    """devices and processes (data parallelism)"""

    # ------------------------------------------------------------ derived values
    def run_name(self) -> str:
        """The run directory's name."""
        if self.run.name:
            return self.run.name
        seeds = f"{self.run.seed}" if self.run.num_seeds == 1 else \
            f"{self.run.seed}-{self.run.seed + self.run.num_seeds - 1}"
        variants = len(sweep.variants(self.run.sweep))
        return f"{self.env}-{self.algo}-s{seeds}" + (f"-x{variants}" if variants > 1 else "")

    def validate(self) -> "TrainConfig":
        """Raises ConfigError naming the first impossible field; returns self.

        Static: the config alone (no devices, no env built). What needs the runtime
        (devices, the env's shapes, the memory estimate) is ``pair_jax.run.build``'s
        pre-flight, which ``make_trainer`` runs."""
        if self.algo not in algorithms.ALGORITHMS:
            raise ConfigError(f"algo (--algo): unknown algorithm {self.algo!r}; known: "
                              f"{sorted(algorithms.ALGORITHMS)}")
        if self.env not in envs_mjx.registry:
            raise ConfigError(
                f"env: unknown env {self.env!r}; known envs: {sorted(envs_mjx.registry)}"
            )
        p, r, n = self.ppo, self.run, self.network
        _positive(p, "num_envs", "unroll_length", "num_minibatches", "num_epochs", where="ppo")
        _positive(r, "total_env_steps", "iterations_per_call", "checkpoint_every",
                  "keep_checkpoints", "num_seeds", where="run")
        if r.init_from and not os.path.exists(r.init_from):
            raise ConfigError(f"run.init_from: {r.init_from!r} does not exist: name a portable "
                              "file (.pair) or a run directory, or leave --init-from out")
        if r.export_every < 0:
            raise ConfigError(f"run.export_every: must be >= 0 (0 = off), got {r.export_every}")
        batch = p.num_envs * p.unroll_length
        _one_of(p, "entropy_reduction", ("sum", "mean"), "ppo")
        if p.minibatch_gather not in ("epoch", "minibatch"):
            raise ConfigError(f"ppo.minibatch_gather: must be 'epoch' or 'minibatch', got "
                              f"{p.minibatch_gather!r}")
        if batch % p.num_minibatches:
            raise ConfigError(
                f"ppo.num_minibatches: batch num_envs x unroll_length = {p.num_envs} x "
                f"{p.unroll_length} = {batch} is not divisible by num_minibatches = "
                f"{p.num_minibatches}"
            )
        for name, lo, hi in [("ppo.gamma", 0.0, 1.0), ("ppo.gae_lambda", 0.0, 1.0)]:
            v = attrgetter(name)(self)
            if not lo <= v <= hi:
                raise ConfigError(f"{name}: {v} is outside [{lo}, {hi}]")
        for name in ["ppo.learning_rate", "ppo.clip_eps", "ppo.max_grad_norm"]:
            if not (v := attrgetter(name)(self)) > 0:
                raise ConfigError(f"{name}: must be > 0, got {v}")
        for name in ["ppo.value_clip_eps", "ppo.value_coef", "ppo.entropy_coef",
                     "ppo.intrinsic_alpha", "run.eval_episodes", "run.eval_every",
                     "run.memory_limit_gb"]:
            if (v := attrgetter(name)(self)) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {v}")
        n.validate("network")
        env_overrides(self.env, self.env_options)
        if self.curriculum.enabled:
            try:
                self.curriculum.validate()
            except ValueError as e:
                raise ConfigError(f"curriculum: {e}") from None
        if (self.pair.online_adaptive and not self.curriculum.enabled and self.algo != "ppo"
                and algorithms.ALGORITHMS[self.algo].phasic):
            raise ConfigError("pair.online_adaptive: ends the online phase on the "
                              "curriculum's switch_offline, but curriculum.enabled is off")
        if "/" in self.run_name() or self.run_name() in (".", ".."):
            raise ConfigError(f"run.name: {self.run_name()!r} is not a valid directory name")
        del r
        if self.algo != "ppo":
            self.pair.validate("pair")
            if problem := algorithms.plan(self).problem:
                raise ConfigError(problem)
        if self.parallel.num_devices < 0:
            raise ConfigError(f"parallel.num_devices: must be >= 0, got {self.parallel.num_devices}")
        self._validate_variants()
        return self

    def _validate_variants(self) -> None:
        """Every variant of ``run.sweep`` is a valid config of its own (ConfigError naming
        the variant and its field)."""
        for name, _ in sweep.parse(self.run.sweep):
            if name not in SWEEPABLE:
                raise ConfigError(
                    f"run.sweep: {name} cannot be swept (only scalars that change no shape, "
                    f"loop length or switch are); sweepable: {', '.join(sorted(SWEEPABLE))}")
        for values in sweep.variants(self.run.sweep):
            if not values:
                continue
            try:
                sweep.variant_config(self, values).validate()
            except ConfigError as e:
                raise ConfigError(f"run.sweep variant {sweep.label(values)}: {e}") from None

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
    (TrainConfig, "pair"): PAIRConfig,
    (TrainConfig, "curriculum"): CurriculumConfig,
    (TrainConfig, "parallel"): ParallelConfig,
    (PAIRConfig, "stores"): StoreConfig,
    (PAIRConfig, "relabel"): RelabelConfig,
    (PAIRConfig, "reduction"): ReductionConfig,
    (PAIRConfig, "bc"): BCConfig,
    (PAIRConfig, "awac"): AWACConfig,
    (PAIRConfig, "dt"): DTConfig,
    (PAIRConfig, "warm_start"): WarmStartConfig,
    (ReductionConfig, "cem"): CEMConfig,
}


def _positive(cfg: Any, *names: str, where: str = "") -> None:
    for name in names:
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            label = f"{where}.{name}" if where else name
            raise ConfigError(f"{label}: must be a positive integer, got {v!r}")


def _one_of(cfg: Any, name: str, choices: tuple[str, ...], where: str) -> None:
    v = getattr(cfg, name)
    if v not in choices:
        raise ConfigError(f"{where}.{name}: must be one of {choices}, got {v!r}")


def batch_size(cfg: TrainConfig) -> int:
    """Transitions per PPO iteration (num_envs x unroll_length)."""
    return cfg.ppo.num_envs * cfg.ppo.unroll_length


def minibatch_size(cfg: TrainConfig) -> int:
    """Transitions per PPO minibatch."""
    return batch_size(cfg) // cfg.ppo.num_minibatches


@dataclass(frozen=True)
class Sweepable:
    """A sweepable field, as its declaration (``swept``) gives it."""

    place: str
    """its leaf in ``pair_jax.hyper.Hyper`` (``section.leaf`` or a top-level ``leaf``)"""
    doc: str
    """its attribute docstring, on one line"""


@functools.lru_cache(maxsize=None)
def _class_bodies(module: str) -> dict[str, list[ast.stmt]]:
    """The body of every class of a module, by name, from one parse of its source."""
    tree = ast.parse(inspect.getsource(sys.modules[module]))
    return {node.name: node.body for node in ast.walk(tree) if isinstance(node, ast.ClassDef)}


def field_docs(cls: type) -> dict[str, str]:
    """A dataclass's attribute docstrings (the string right after each field, what tyro
    shows as ``--help``), each on one line."""
    body = _class_bodies(cls.__module__)[cls.__name__]
    return {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)
            and isinstance(b.value.value, str)}


def sweepable_fields(cls: type = None, prefix: str = "") -> dict[str, Sweepable]:
    """Every field declared with ``swept`` under ``cls`` (default ``TrainConfig``), by
    dotted path, in declaration order."""
    cls = TrainConfig if cls is None else cls
    docs, out = field_docs(cls), {}
    for f in dataclasses.fields(cls):
        path = prefix + f.name
        if SWEPT in f.metadata:
            out[path] = Sweepable(f.metadata[SWEPT] or path.removeprefix("pair."),
                                  docs.get(f.name, ""))
        elif dataclasses.is_dataclass(f.default_factory):
            out.update(sweepable_fields(f.default_factory, path + "."))
    return out


SWEEPABLE: dict[str, Sweepable] = sweepable_fields()
"""the fields ``run.sweep`` may vary (declared with ``swept``), by dotted path"""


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


