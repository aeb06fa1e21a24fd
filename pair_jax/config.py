"""Every knob of a run, as frozen dataclasses with one-line docs, plus paper presets.

``TrainConfig`` holds the env, the algorithm (``pair_jax.algorithms``), PPO, networks,
run settings and ``pair``: the PAIR building blocks (N_online, the episode stores,
relabeling, task reduction with its CEM, the offline BC phase and the SL loss that
SIL / SIR join to PPO's). The presets carry the paper's Table 2 for every algorithm.

Shapes and loop lengths are static fields; nothing derived is written back into a
config (see the ``*_per_*`` helper functions). ``TrainConfig.validate()`` rejects
impossible settings before anything is compiled, naming the offending field.
The command line (``pair_jax.cli``) is generated from these classes by tyro, so
each field's docstring is its ``--help`` text.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

import envs_mjx
from pair_jax import algorithms
from pair_jax.curriculum import CurriculumConfig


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
    kind: Literal["mlp", "tokens"] = "mlp"
    """'mlp' on the flat observation, or 'tokens': the object-token transformer
    (pair_jax.token_net) on the env's object_tokens (stacking)"""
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
    """standardise the PPO advantages (over advantage_norm_scope)"""
    advantage_norm_scope: Literal["batch", "minibatch"] = "batch"
    """standardise over the whole batch of an iteration (the authors' code) or within each
    minibatch (brax's, this project's earlier default)"""
    intrinsic_alpha: float = 0.0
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
    init_std: float | None = None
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
    """reduce only failed tasks of level (n_to_stack) >= this; envs without levels reduce all"""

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

    beta: float = 1.0
    """temperature of the weight exp((R - V) / beta)"""
    weight_clip: float | None = None
    """upper bound on the weight; None = no clip (the authors' code)"""
    ent_coef: float = 0.01
    """entropy bonus coefficient in the BC loss"""
    log_prob_floor: float = -14.0
    """log pi(a|s,g) is floored here before weighting (the authors' code)"""
    epochs: int = 10
    """passes over the dataset per offline phase (M_epoch)"""
    batch_size: int = 64
    """transitions per BC minibatch (m)"""
    learning_rate: float = 2.5e-4
    """Adam learning rate of the offline phase"""
    adam_eps: float = 1e-5
    """Adam epsilon of the offline phase"""
    max_grad_norm: float = 0.5
    """global-norm gradient clipping of the offline phase"""

    def validate(self, where: str = "bc") -> None:
        _positive(self, "batch_size", where=where)
        if not isinstance(self.epochs, int) or self.epochs < 0:
            raise ConfigError(f"{where}.epochs: must be an integer >= 0, got {self.epochs!r}")
        for name in ("beta", "learning_rate", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{where}.{name}: must be > 0, got {getattr(self, name)}")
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
    actor_lr: float = 3e-4
    """Adam learning rate of the actor"""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin Q critics"""
    max_grad_norm: float = 10.0
    """global-norm gradient clipping (actor and critics apart)"""
    tau: float = 0.005
    """Polyak rate of the target critics"""
    temperature: float = 1.0
    """lambda of the actor's weight exp(A(s, a) / lambda)"""
    normalize_weights: bool = True
    """weights as a softmax over the minibatch times its size (the reference code) instead
    of raw exp(A / lambda)"""
    weight_clip: float | None = None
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
    sl_coef: float = 0.1
    """c_SL: weight of the SL loss joined to PPO's loss (sil, sir)"""
    sl_value_coef: float = 0.01
    """weight of SIL's value loss 0.5 max(R - V_s, 0)^2 on demonstrations (sil, sir)"""
    self_success_ratio: float | None = None
    """keep round(this x reduction episodes) online successes in the dataset, drawn without
    replacement (authors' stacking: 0.1; algorithms that reduce); None keeps all"""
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
    pair_jax.portable) every this many calls and at the end; 0 = off"""
    resume_from: str = ""
    """a portable checkpoint (.pair file) to continue from, on any machine: fresh env
    tasks, counters and metrics.csv continue; a checkpoint in the run directory wins"""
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
    algo: Literal["pair", "pair_no_rint", "pair_no_reduction", "pair_no_relabel", "ppo",
                  "sil", "sir", "gcsl", "gcsl_buffer", "phasic_awac", "phasic_dt"] = "pair"
    """algorithm (pair_jax.algorithms): pair (the default) and its ablations; ppo; sil / sir (SL joined
    to PPO); gcsl (phasic SL, no RL) and gcsl_buffer (dataset kept across phases);
    phasic_awac / phasic_dt (offline-RL variants of PAIR's SL phase, Sec. 6.1)"""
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
        return f"{self.env}-{self.algo}-s{seeds}"

    def validate(self, check_memory: bool = True) -> "TrainConfig":
        """Raises ConfigError naming the first impossible field; returns self.

        ``check_memory``: also the memory estimate against the device's memory (or
        ``run.memory_limit_gb``), ``pair_jax.memory.check``."""
        if self.env not in envs_mjx.registry:
            raise ConfigError(
                f"env: unknown env {self.env!r}; known envs: {sorted(envs_mjx.registry)}"
            )
        p, r, n = self.ppo, self.run, self.network
        _positive(self, "ppo.num_envs", "ppo.unroll_length", "ppo.num_minibatches",
                  "ppo.num_epochs", "run.total_env_steps", "run.iterations_per_call",
                  "run.checkpoint_every", "run.keep_checkpoints", "run.num_seeds")
        if r.export_every < 0:
            raise ConfigError(f"run.export_every: must be >= 0 (0 = off), got {r.export_every}")
        batch = p.num_envs * p.unroll_length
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
            v = _get(self, name)
            if not lo <= v <= hi:
                raise ConfigError(f"{name}: {v} is outside [{lo}, {hi}]")
        for name in ["ppo.learning_rate", "ppo.clip_eps", "ppo.max_grad_norm"]:
            if not _get(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0, got {_get(self, name)}")
        for name in ["ppo.value_clip_eps", "ppo.value_coef", "ppo.entropy_coef",
                     "ppo.intrinsic_alpha", "run.eval_episodes", "run.eval_every",
                     "run.memory_limit_gb"]:
            if _get(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {_get(self, name)}")
        n.validate("network")
        env_overrides(self)
        if self.curriculum.enabled:
            try:
                self.curriculum.validate()
            except ValueError as e:
                raise ConfigError(f"curriculum: {e}") from None
        if (self.pair.online_adaptive and not self.curriculum.enabled and self.algo != "ppo"
                and algorithms.resolve(self).phasic):
            raise ConfigError("pair.online_adaptive: ends the online phase on the "
                              "curriculum's switch_offline, but curriculum.enabled is off")
        if "/" in self.run_name() or self.run_name() in (".", ".."):
            raise ConfigError(f"run.name: {self.run_name()!r} is not a valid directory name")
        del r
        if self.algo not in algorithms.ALGORITHMS:
            raise ConfigError(f"algo: unknown algorithm {self.algo!r}; known: "
                              f"{sorted(algorithms.ALGORITHMS)}")
        if self.algo != "ppo":
            self.pair.validate("pair")
            algorithms.validate(self, ConfigError)
        if self.parallel.num_devices < 0:
            raise ConfigError(f"parallel.num_devices: must be >= 0, got {self.parallel.num_devices}")
        from pair_jax import memory, parallel  # noqa: PLC0415  (they import this module)

        parallel.check(self)  # the data axis divides every batch
        if check_memory:
            memory.check(self)  # the estimate against the device's memory (GPU) or a set cap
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


def _get(cfg: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _positive(cfg: Any, *names: str, where: str = "") -> None:
    for name in names:
        v = _get(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            label = f"{where}.{name}" if where else name
            raise ConfigError(f"{label}: must be a positive integer, got {v!r}")


def _one_of(cfg: Any, name: str, choices: tuple[str, ...], where: str) -> None:
    v = getattr(cfg, name)
    if v not in choices:
        raise ConfigError(f"{where}.{name}: must be one of {choices}, got {v!r}")


# ------------------------------------------------------------------ env options
def env_config_class(env: str) -> type | None:
    """The config dataclass an env's constructor takes (its ``config`` argument), if any."""
    init = envs_mjx.registry[env].__init__
    try:
        hint = typing.get_type_hints(init).get("config")
    except (NameError, TypeError):
        return None
    candidates = typing.get_args(hint) or (hint,)
    return next((c for c in candidates if dataclasses.is_dataclass(c)), None)


def env_overrides(cfg: TrainConfig) -> dict[str, Any]:
    """The env's keyword overrides from ``cfg.env_options`` (``KEY=VALUE`` strings).

    Values are typed by the field types of the env's config class (int, float, bool,
    str, Literal choices, ``X | None``, tuples as comma-separated values); an env
    without a config class gets Python literals (else the raw string). Raises
    ConfigError naming ``env_options`` for a malformed, repeated or unknown key or a
    value of the wrong type.
    """
    if cfg.env not in envs_mjx.registry:
        raise ConfigError(f"env: unknown env {cfg.env!r}; known envs: {sorted(envs_mjx.registry)}")
    klass = env_config_class(cfg.env)
    hints = typing.get_type_hints(klass) if klass is not None else {}
    out: dict[str, Any] = {}
    for item in cfg.env_options:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"env_options: {item!r} is not KEY=VALUE")
        if key in out:
            raise ConfigError(f"env_options: {key!r} is given twice")
        if klass is not None and key not in hints:
            raise ConfigError(f"env_options: {cfg.env!r} has no option {key!r}; its options: "
                              f"{sorted(f.name for f in dataclasses.fields(klass))}")
        try:
            out[key] = _parse_value(text.strip(), hints[key]) if key in hints else _literal(text)
        except ValueError as e:
            raise ConfigError(f"env_options: {key}={text!r}: {e}") from None
    return out


def _literal(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _parse_value(text: str, hint: Any) -> Any:
    """``text`` as a value of type ``hint``; raises ValueError saying what was expected."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        if text not in args:
            raise ValueError(f"must be one of {args}")
        return text
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() == "none":
            return None
        rest = [a for a in args if a is not type(None)]
        for a in rest:
            try:
                return _parse_value(text, a)
            except ValueError:
                pass
        raise ValueError(f"must be one of the types {rest} or None")
    if origin is tuple:
        parts = [p.strip() for p in text.strip("()").split(",") if p.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse_value(p, args[0]) for p in parts)
        if len(parts) != len(args):
            raise ValueError(f"needs {len(args)} comma-separated values")
        return tuple(_parse_value(p, a) for p, a in zip(parts, args))
    if hint is bool:
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise ValueError("must be true or false")
    if hint is int:
        return int(text)
    if hint is float:
        return float(text)
    if hint is str:
        return text
    raise ValueError(f"options of type {hint} cannot be set from the command line")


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
    # Paper: 4 workers x 4096 steps = 16384 transitions per PPO iteration, MLP 400-300,
    # N_online = 10 * 2^14 (10 PPO iterations per phase). PAIR on Push uses goal
    # relabeling only (Sec. 6.1): task reduction is off unless asked for.
    no_reduction = ReductionConfig(enabled=False, chunk=1024 if scale == "gpu" else 0)
    if scale == "gpu":
        ppo = PPOConfig(num_envs=1024, unroll_length=16, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=20_000_000, iterations_per_call=10, eval_episodes=1024)
        pair = PAIRConfig(online_steps=10 * 2**14, reduction=no_reduction,
                          stores=StoreConfig(demo_capacity=16384, failure_capacity=4096))
    else:
        ppo = PPOConfig(num_envs=64, unroll_length=32, num_minibatches=8, num_epochs=4,
                        learning_rate=1e-3, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=200_000, iterations_per_call=4, eval_every=5)
        pair = PAIRConfig(online_steps=10 * 2048, reduction=no_reduction,
                          stores=StoreConfig(demo_capacity=2048, failure_capacity=512))
    return TrainConfig(env="push", algo="pair", ppo=ppo, network=NetworkConfig(), run=run, pair=pair)


def _antmaze(scale: str) -> TrainConfig:
    # Paper: 64 workers x 4096 steps = 262144 transitions per PPO iteration, MLP 256-256,
    # Gaussian policy with state-independent log-std; N_online = 20 * 2^18 (20 PPO
    # iterations per phase); relabeling and task reduction (sub-goal = torso xy).
    net = NetworkConfig(policy_hidden=(256, 256), value_hidden=(256, 256))
    if scale == "gpu":
        ppo = PPOConfig(num_envs=4096, unroll_length=64, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=200_000_000, iterations_per_call=4, eval_episodes=1024)
        # >= 5.2M / 500 = 10486 episodes per phase; reduction in 3 chunks of 4096 tasks
        pair = PAIRConfig(online_steps=20 * 2**18,
                          stores=StoreConfig(demo_capacity=32768, failure_capacity=12288),
                          reduction=ReductionConfig(chunk=4096))
    else:
        ppo = PPOConfig(num_envs=16, unroll_length=64, num_minibatches=4, num_epochs=4,
                        intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=20_480, iterations_per_call=2, eval_every=5,
                        eval_episodes=8)
        pair = PAIRConfig(online_steps=4 * 1024,
                          stores=StoreConfig(demo_capacity=64, failure_capacity=16),
                          reduction=ReductionConfig(cem=CEMConfig(population=256)))
    # phasic AWAC switches phases as often as PAIR does (B.2.1 says so for Push)
    pair = dataclasses.replace(pair, awac=AWACConfig(online_steps=pair.online_steps))
    return TrainConfig(env="antmaze", algo="pair", ppo=ppo, network=net, run=run, pair=pair)


def _stacking(scale: str) -> TrainConfig:
    # Paper (Sec. 6.3, B.1.3, B.3): 64 workers x 4096 steps = 262144 transitions per PPO
    # iteration; object-token transformer (2 blocks, 1 head, width 64) with separate
    # policy and critic; curriculum on the cubes to stack (70% current level, advance
    # at mean success 0.6) with an adaptive N_online: the online phase ends when the
    # curriculum advances while success at the new level is below 0.5. The paper gives
    # no upper bound; 20 PPO iterations (as AntMaze; the authors' code reduces and
    # clones every 10-20 iterations) is the most a phase runs.
    # As the authors' code: only tasks of >= 2 cubes are reduced, and the dataset keeps
    # about 0.1 online successes per reduction episode.
    net = NetworkConfig(kind="tokens")
    if scale == "gpu":
        ppo = PPOConfig(num_envs=4096, unroll_length=64, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=150_000_000, eval_episodes=512, eval_every=5)
        pair = PAIRConfig(online_steps=20 * 2**18, online_adaptive=True,
                          self_success_ratio=0.1,
                          stores=StoreConfig(demo_capacity=16384, failure_capacity=8192),
                          reduction=ReductionConfig(chunk=512, min_level=2))
        return TrainConfig(env="stacking", algo="pair", ppo=ppo, network=net, run=run,
                           pair=pair, curriculum=CurriculumConfig(enabled=True, n_levels=6))
    ppo = PPOConfig(num_envs=16, unroll_length=32, num_minibatches=4, num_epochs=2,
                    intrinsic_alpha=0.5)
    run = RunConfig(total_env_steps=16 * 2048, eval_every=4, eval_episodes=8)
    pair = PAIRConfig(online_steps=4 * 512, online_adaptive=True, self_success_ratio=0.1,
                      stores=StoreConfig(demo_capacity=64, failure_capacity=16),
                      reduction=ReductionConfig(cem=CEMConfig(population=64), min_level=2),
                      bc=BCConfig(epochs=2))
    cur = CurriculumConfig(enabled=True, n_levels=2, window=100, min_episodes=20)
    return TrainConfig(env="stacking", env_options=("n_cubes=2",), algo="pair", ppo=ppo,
                       network=net, run=run, pair=pair, curriculum=cur)


_PRESETS = {"push": _push, "antmaze": _antmaze, "stacking": _stacking}

CPU_SMOKE_PRESETS = frozenset({"antmaze", "stacking"})
"""envs whose CPU preset only checks the pipeline (too small to solve the task)"""


def register_preset(env: str, fn) -> None:
    """Adds a preset builder ``fn(scale) -> TrainConfig`` for ``env``."""
    _PRESETS[env] = fn
