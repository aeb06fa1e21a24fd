"""Physics acceptance checks of the stacking scene, as batched jitted rollouts over an env.

A setting of the physics (``StackingConfig``'s timestep, solver and contact fields) is
acceptable when the scene still does what stacking needs:

* ``pick_place``: a scripted controller (``script_step``: above the target, down,
  close, lift, carry, lower, open, retreat), acting through the env's 21-bin actions,
  builds towers of 2, 3, 4 and 2 cubes (``scripted_layouts``), each success after a
  pick, a carry and a release, the base towers undisturbed, cubes never
  interpenetrating;
* ``tower``: a constructed resting tower of all ``n_cubes`` (``tower_layout``), held
  still, drifts less than ``TOWER_DRIFT`` over 10 s once it has settled.

The controllers are ``envs_mjx.stacking.scripts`` (they also drive
``benchmarks/stacking_probe.py``).

``acceptance(env, batch)`` runs both (one compiled rollout program, ``make_rollout``)
and returns named metrics with ``pick_place_ok`` / ``tower_ok``; the bounds below are
those of ``tests/test_stacking.py``, which builds its rollouts from the same pieces.
Penetration is measured from MJX's contact arrays of each control step's last physics
step (``pen_cubes`` cube into cube, ``pen_table`` cube into table, ``pen_hand`` hand
into cube, m, >= 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.base import bins_to_action
from envs_mjx.physics import OVERFLOW_KEY, CapacityError, overflow_message
from envs_mjx.stacking.env import Stacking
from envs_mjx.stacking.scripts import script_init, script_step
from envs_mjx.stacking.geometry import CUBE_DIM, HALF, ROBOT_DIM
from envs_mjx.stacking.tasks import Layout, tower_height

# ------------------------------------------------------------------ bounds
# Where the acceptance bounds come from (AMD EPYC 2-core CPU, 2026-12-17, the default
# physics, ``acceptance(env, 4)``): the scripted controller is deterministic, so the
# spread is that of 4 runs with every layout shifted by up to 2 cm (the first unshifted),
# with each Cholesky lowering (8 runs of 4 pick-and-places, 4 towers each).
PICK_PLACE_MIN_STEP = 10
"""a scripted success must come after this many control steps (pick, carry, release):
the unshifted layouts first succeed at steps 27, 36, 37 and 28 with either lowering
(2.7x margin; a success before the cube is carried is a misjudged one)"""
PICK_PLACE_PEN_CUBES = 2e-3
"""deepest cube-cube penetration (m) allowed during the scripted pick-and-place: 0.50
(HLO) and 0.51 mm (LAPACK) on the unshifted layouts the tests run (4x margin); 0.42-1.78
mm over the shifted runs (the worst, LAPACK: a placement's transient)"""
PICK_PLACE_BASE_MOVE = 3e-3
"""largest displacement (m) of a base-tower cube by the scripted pick-and-place: 0.08
mm in all 8 runs (36x margin; a base knocked aside moves centimetres)"""
TOWER_SETTLE_S = 0.56
"""simulated time (s) a constructed tower may take to settle (its soft contacts bounce):
the largest per-step cube motion of 4 towers at 80 ms steps is 3.4 mm, 0.19 mm, then
13-15 um at step 3 and 3-10 um on (the resting jitter), either lowering: settled after
0.24 s, 2.3x margin"""
TOWER_WINDOW_S = 10.0
"""simulated time (s) over which a settled tower's drift is measured"""
TOWER_DRIFT = 1e-3
"""largest drift (m) of any cube of a settled tower over ``TOWER_WINDOW_S``: 0.018 (HLO)
and 0.020 mm (LAPACK) in all runs (50x margin; solref 0.02 creeps 1 mm, PHYSICS.md)"""
RANDOM_BATCHES = 8
"""random play judged by the tests: this many batches of 4 sampled tasks (2 uniform
random, 2 noisy-scripted), 64 control steps each (32 episodes, 2048 steps)"""
WEDGE = 1e-2
"""a cube-into-table sink (m) deeper than this is a wedging event (PHYSICS.md): 2.9x the
worst block's 99th-percentile sink (3.5 mm, below) and under the 2-3.4 cm of a traced
wedge; issue 30's target for the deepest sink"""
# Where the random-play bounds come from (AMD EPYC 2-core CPU, 2026-12-17, the default
# physics, batches of 4 as the tests run them, tasks 4g..4g+3 of the tests' 512 samples,
# keys PRNGKey(1) then PRNGKey(1000 + g)): the statistic of each 32-episode block (the
# tests' sample size), 8 blocks (256 episodes) with each Cholesky lowering (HLO, as
# envs_mjx runs; LAPACK, as tests/test_stacking.py runs). The maxima they replace are
# chaotic: the deepest sink of the tests' first 4 episodes is 3.4 cm with LAPACK and
# 1.0 cm with HLO; over 256 episodes it reaches 5.2 cm (HLO) and 6.7 cm (LAPACK).
RANDOM_PEN_TABLE_P99 = 5e-3
"""99th percentile over the random-play steps of the deepest cube-into-table sink (m);
blocks 1.3-3.3 mm (HLO), 1.1-3.5 mm (LAPACK): 1.4x the worst block"""
RANDOM_WEDGE_FRAC = 1e-2
"""fraction of the random-play steps with a sink deeper than ``WEDGE``; blocks 0-0.24%
(HLO), 0-0.29% (LAPACK; at most 6 steps of 2048): 3.4x the worst block"""
RANDOM_PEN_CUBES_P99 = 1e-3
"""99th percentile over the random-play steps of the deepest cube-cube penetration (m);
blocks 0.09-0.42 mm (HLO), 0.06-0.24 mm (LAPACK): 2.4x the worst block"""
RANDOM_PEN_CUBES_FRAC = 5e-3
"""fraction of the random-play steps with a cube-cube penetration deeper than 5 mm;
blocks 0-0.1% with either lowering (at most 2 steps of 2048): 5x the worst block"""

HORIZON = 32
"""control steps per call of the rollout program (``make_rollout``)"""
PICK_PLACE_CHUNKS = 2
"""rollout calls of the scripted pick-and-place (64 control steps)"""
TOWER_CHUNKS = 5
"""rollout calls of the resting tower (160 control steps, 12.8 s at 80 ms; more where
the control step is shorter)"""

#: modes of the rollout program, per env
SCRIPTED, RANDOM, HOLD, NOISY = range(4)


# ------------------------------------------------------------------ rollout
def _pair_masks(env: Stacking):
    """``geom [k, 2] -> (cube-cube, cube-table, hand-cube)`` masks of contact pairs, cube
    geoms found by their bodies (so that a capsule cube counts as its cube)."""
    m = env.mj_model
    cube_bodies = np.array([m.body(f"cube{i}").id for i in range(env.n_cubes)])
    hand_bodies = np.array([m.body(b).id for b in ("hand", "finger_l", "finger_r")])
    body, table = jnp.asarray(m.geom_bodyid), m.geom("table").id

    def masks(geom):
        g1, g2 = geom[:, 0], geom[:, 1]
        cube1, cube2 = jnp.isin(body[g1], cube_bodies), jnp.isin(body[g2], cube_bodies)
        hand1, hand2 = jnp.isin(body[g1], hand_bodies), jnp.isin(body[g2], hand_bodies)
        on_table = (g1 == table) | (g2 == table)
        return cube1 & cube2, on_table & (cube1 | cube2), (hand1 & cube2) | (cube1 & hand2)

    return masks


def penetration_fn(env: Stacking):
    """``batched data -> {pen_cubes, pen_table, pen_hand: [B]}``: the deepest penetrations
    (m, >= 0) among the last physics step's contacts of each env. Under JAX each env has
    its contact slots; under Warp all envs share one pool (its first ``nacon`` entries,
    each with its world id)."""
    pair_masks, names = _pair_masks(env), ("pen_cubes", "pen_table", "pen_hand")

    def one_jax(data):
        c = data._impl.contact  # MJX contact arrays of the last physics step
        return [jnp.maximum(0.0, -jnp.min(jnp.where(mask, c.dist, jnp.inf)))
                for mask in pair_masks(c.geom)]

    def batch_warp(data):
        impl, b = data._impl, data.qpos.shape[0]
        valid = jnp.arange(impl.contact__dist.shape[0]) < impl.nacon[0]
        world = jnp.where(valid, impl.contact__worldid, b)  # unused entries: segment b
        return [jnp.maximum(0.0, jax.ops.segment_max(
            jnp.where(mask & valid, -impl.contact__dist, 0.0), world, num_segments=b + 1)[:b])
            for mask in pair_masks(impl.contact__geom)]

    batch = batch_warp if env.physics.warp else jax.vmap(one_jax)
    return lambda data: dict(zip(names, batch(data)))


def make_rollout(env: Stacking, horizon: int = HORIZON, observe=None):
    """A jitted batched rollout ``(state, script, mode [B], key) -> (state, script, out)``.

    Each env acts by its mode: the scripted controller, uniform random bins, hold
    (no movement, the finger target kept on its bin) or the script with 30% random
    actions. ``out`` holds per step ``[horizon, B]`` what ``observe(state)`` returns of
    the state each step reached (one env's, unbatched); by default (``default_observe``)
    ``obs``, ``success``, ``at_rest``, ``success_under_goal``, ``truncation``, ``done``
    and the deepest penetrations of the step's last physics step (``pen_cubes``,
    ``pen_table``, ``pen_hand``; taken over the batch, ``penetration_fn``, since
    under Warp the contacts are one pool for all envs).
    """
    nb = env.action_bins
    penetration = penetration_fn(env) if observe is None else None
    observe = observe or default_observe(env)

    def one(state, script, mode, key):
        k1, k2 = jax.random.split(key)
        bins_s, script = script_step(env, state.obs, script)
        bins_r = jax.random.randint(k1, (4,), 0, nb)
        finger_now = state.pipeline_state.ctrl[-1] / env.config.finger_max * (nb - 1)
        bins_h = (
            jnp.array([(nb - 1) // 2] * 3 + [0]).at[3].set(jnp.round(finger_now).astype(jnp.int32))
        )
        noisy = jnp.where(jax.random.bernoulli(k2, 0.3), bins_r, bins_s)
        bins = jnp.select(
            [mode == SCRIPTED, mode == RANDOM, mode == HOLD], [bins_s, bins_r, bins_h], noisy
        )
        state = env.step(state, bins_to_action(bins, nb))
        return state, script, observe(state)

    batched = jax.vmap(one)

    @jax.jit
    def rollout(state, script, mode, key):
        def body(carry, k):
            st, sc = carry
            st, sc, out = batched(st, sc, mode, jax.random.split(k, mode.shape[0]))
            if penetration is not None:
                out = {**out, **penetration(st.pipeline_state)}
            return (st, sc), out

        (state, script), out = jax.lax.scan(body, (state, script), jax.random.split(key, horizon))
        return state, script, out

    return rollout


def default_observe(env: Stacking):
    """``make_rollout``'s default per-step outputs of one env's state (see there; the
    penetrations are added over the batch)."""

    def observe(state):
        return {
            "obs": state.obs,
            "success": state.info["success"],
            "at_rest": state.info["at_rest"],
            "success_under_goal": env.success(state, state.info["goal"]),
            "truncation": state.info["truncation"],
            "done": state.done,
            **{k: state.info[k] for k in (OVERFLOW_KEY,) if k in state.info},
        }

    return observe


def _concat(chunks):
    return jax.tree.map(lambda *x: np.concatenate([np.asarray(v) for v in x]), *chunks)


def run(rollout, state, modes, key, chunks: int):
    """Rolls ``state`` out for ``chunks`` calls of ``rollout``; returns (final state,
    outputs ``[t, b]`` as numpy). Raises ``CapacityError`` (the option to raise named)
    if the physics overflowed Warp's capacities on any step."""
    script = jax.vmap(script_init)(state.obs)
    outs = []
    for c in range(chunks):
        state, script, out = rollout(state, script, jnp.asarray(modes), jax.random.fold_in(key, c))
        outs.append(out)
    out = _concat(outs)
    if OVERFLOW_KEY in out and np.any(out[OVERFLOW_KEY]):
        raise CapacityError(overflow_message(int(np.bitwise_or.reduce(out[OVERFLOW_KEY].ravel()))))
    return state, out


# ------------------------------------------------------------------ layouts
def layout(
    env: Stacking,
    base_xy,
    n_base: int,
    free_xy,
    target: int | None = None,
    eef=(0.3, -0.2, 0.15),
    n_to_stack: int = 1,
    finger: float = 0.0,
    absent=(),
) -> Layout:
    """A hand-made layout: cubes ``0..n_base-1`` form the base tower at ``base_xy``,
    the next ones lie on the table at ``free_xy`` (one xy each), ids in ``absent``
    are parked; the target defaults to the first free cube."""
    n = env.n_cubes
    pos = np.zeros((n, 3), np.float32)
    mask = np.ones(n, np.float32)
    base = np.zeros(n, np.float32)
    for i in range(n_base):
        pos[i] = [base_xy[0], base_xy[1], float(tower_height(i))]
        base[i] = 1
    free = [i for i in range(n_base, n) if i not in absent]
    for i, xy in zip(free, free_xy, strict=False):
        pos[i] = [xy[0], xy[1], HALF]
    for i in absent:
        mask[i] = 0
    return Layout(
        eef=jnp.asarray(eef, jnp.float32),
        finger=jnp.asarray(finger, jnp.float32),
        cube_pos=jnp.asarray(pos),
        cube_mask=jnp.asarray(mask),
        base_mask=jnp.asarray(base),
        target=jnp.asarray(n_base if target is None else target, jnp.int32),
        n_to_stack=jnp.asarray(n_to_stack, jnp.int32),
        base_xy=jnp.asarray(base_xy, jnp.float32),
    )


def stack_layouts(layouts: list[Layout]) -> Layout:
    """Batches layouts along a new leading axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *layouts)


#: the scripted pick-and-place tasks at 6 cubes: (base xy, base size, free cubes' xy, parked)
_SCRIPTED = (
    ((0.45, 0.05), 1, ((0.3, -0.15), (0.55, -0.2), (0.3, 0.2), (0.55, 0.2), (0.4, -0.1)), ()),
    ((0.5, -0.1), 2, ((0.3, 0.15), (0.35, -0.2), (0.55, 0.18), (0.42, 0.1)), ()),
    ((0.35, 0.0), 3, ((0.55, 0.15), (0.5, -0.2), (0.58, -0.05)), ()),
    ((0.5, 0.1), 1, ((0.3, -0.2),), (2, 3, 4, 5)),
)


def scripted_layouts(env: Stacking) -> list[Layout]:
    """Four pick-and-place tasks: towers of 2, 3, 4 and 2 (with four cubes parked) at
    6 cubes; with fewer cubes the bases shrink to leave a target (``n_cubes - 1`` at most)."""
    n = env.n_cubes
    out = []
    for base_xy, n_base, free_xy, absent in _SCRIPTED:
        nb = min(n_base, n - 1)
        out.append(layout(env, base_xy, nb, free_xy, absent=tuple(i for i in absent if nb < i < n)))
    return out


def tower_layout(env: Stacking, base_xy=(0.45, 0.0), eef=(0.3, -0.2, 0.15)) -> Layout:
    """A constructed resting tower of all ``n_cubes`` at ``base_xy``, its top cube the
    target (in place), the hand far away."""
    n = env.n_cubes
    a = layout(env, base_xy, n - 1, [(0.0, 0.0)], eef=eef)
    top = jnp.array([base_xy[0], base_xy[1], float(tower_height(n - 1))], jnp.float32)
    return a.replace(cube_pos=a.cube_pos.at[n - 1].set(top))


def tile(layouts: list[Layout], batch: int) -> list[Layout]:
    """``batch`` layouts, cycling through ``layouts``."""
    return [layouts[i % len(layouts)] for i in range(batch)]


def start_states(env: Stacking, layouts: list[Layout], key, reset_task=None):
    """``(layout batch, reset states)`` of hand-made layouts (``reset_task``: a jitted
    vmapped ``env.reset_task``, made here when not given)."""
    lay = stack_layouts(layouts)
    start, goal = jax.vmap(env.compose)(lay)
    reset_task = reset_task or jax.jit(jax.vmap(env.reset_task))
    return lay, reset_task(jax.random.split(key, len(layouts)), start, goal)


# ------------------------------------------------------------------ metrics
def cube_positions(env: Stacking, obs: jax.Array) -> jax.Array:
    """Cube positions ``[..., n, 3]`` from observations ``[..., obs]``."""
    n = env.n_cubes
    cubes = obs[..., ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n]
    return cubes.reshape(cubes.shape[:-1] + (n, CUBE_DIM))[..., :3]


def tower_drift(env: Stacking, obs: jax.Array) -> jax.Array:
    """Per env, the largest displacement (m) of any cube over ``TOWER_WINDOW_S`` after
    ``TOWER_SETTLE_S`` of settling; ``obs [t, ...]`` from the tower's first step on."""
    settled = round(TOWER_SETTLE_S / env.dt)
    end = settled + round(TOWER_WINDOW_S / env.dt)
    pos = cube_positions(env, obs)
    if obs.shape[0] <= end:
        raise ValueError(f"tower_drift needs more than {end} steps, got {obs.shape[0]}")
    return jnp.abs(pos[settled : end + 1] - pos[settled]).max(axis=(0, -2, -1))


def tower_metrics(env: Stacking, out: dict) -> dict:
    """Named metrics of held-still towers (``out`` from ``run``, every env a tower)."""
    drift = tower_drift(env, out["obs"])
    finite = bool(np.isfinite(out["obs"]).all())
    worst = float(np.nan_to_num(np.max(drift), nan=np.inf))
    return {
        "tower_drift_m": worst,
        "tower_pen_cubes_m": float(np.max(out["pen_cubes"])),
        "tower_finite": finite,
        "tower_ok": finite and worst < TOWER_DRIFT,
    }


def random_play_metrics(out: dict) -> dict:
    """Robust statistics of random play (``out`` from ``run``, any batch): per-step
    99th percentiles and the fractions of steps over a depth, never the maximum (a
    chaotic quantity: one wedge in a few episodes sets it, and which one differs between
    CPUs and Cholesky lowerings); ``random_play_ok`` when all are within the bounds."""
    table, cubes = np.asarray(out["pen_table"]), np.asarray(out["pen_cubes"])
    m = {
        "random_pen_table_p99_m": float(np.percentile(table, 99)),
        "random_wedge_frac": float(np.mean(table > WEDGE)),
        "random_pen_cubes_p99_m": float(np.percentile(cubes, 99)),
        "random_pen_cubes_frac": float(np.mean(cubes > 5e-3)),
        "random_finite": bool(np.isfinite(out["obs"]).all()),
    }
    m["random_play_ok"] = (m["random_finite"] and m["random_pen_table_p99_m"] < RANDOM_PEN_TABLE_P99
                           and m["random_wedge_frac"] < RANDOM_WEDGE_FRAC
                           and m["random_pen_cubes_p99_m"] < RANDOM_PEN_CUBES_P99
                           and m["random_pen_cubes_frac"] < RANDOM_PEN_CUBES_FRAC)
    return m


def pick_place_metrics(env: Stacking, lay: Layout, final, out: dict) -> dict:
    """Named metrics of a scripted pick-and-place batch (``out`` from ``run``): the
    fraction of envs that succeeded, how many succeeded too early, misplaced at their
    first success, the base towers' largest displacement, the deepest cube-cube
    penetration; ``pick_place_ok`` when every env passes every bound."""
    success = np.asarray(out["success"]) > 0.5  # [t, b]
    b = success.shape[1]
    rows = np.arange(b)
    first = success.argmax(axis=0)
    goal = np.asarray(final.info["goal"])
    target = goal[:, 3:].argmax(-1)
    obs_first = np.asarray(out["obs"])[first, rows]
    at_goal = np.asarray(cube_positions(env, obs_first))[rows, target]
    placed = (np.linalg.norm(at_goal - goal[:, :3], axis=-1) < env.config.goal_threshold) & (
        np.linalg.norm(obs_first[:, :3] - goal[:, :3], axis=-1) > env.config.eef_clearance
    )
    r = env._robot_nq
    qpos = np.asarray(final.pipeline_state.qpos)[:, r:].reshape(b, env.n_cubes, 7)[..., :3]
    base = np.asarray(lay.base_mask) > 0.5
    moved = np.abs(qpos[base] - np.asarray(lay.cube_pos)[base])
    base_move = float(np.nan_to_num(moved.max(), nan=np.inf)) if moved.size else 0.0
    finite = bool(np.isfinite(out["obs"]).all())
    succeeded = success.any(axis=0)
    pen = float(np.max(out["pen_cubes"]))
    ok = (succeeded.all() and bool(np.all(first > PICK_PLACE_MIN_STEP)) and placed.all()
          and base_move < PICK_PLACE_BASE_MOVE and pen < PICK_PLACE_PEN_CUBES and finite)
    return {
        "pick_place_success_rate": float(succeeded.mean()),
        "pick_place_too_early": int(np.sum(succeeded & (first <= PICK_PLACE_MIN_STEP))),
        "pick_place_misplaced": int(np.sum(succeeded & ~placed)),
        "pick_place_base_move_m": base_move,
        "pick_place_pen_cubes_m": pen,
        "pick_place_finite": finite,
        "pick_place_ok": bool(ok),
    }


def acceptance(env: Stacking, batch: int = 64, key=None, rollout=None) -> dict:
    """Both checks on ``env`` at ``batch`` envs each (one compiled rollout program):
    ``batch`` scripted pick-and-places (``scripted_layouts`` cycled) and ``batch``
    resting towers (``tower_layout`` at 16 positions around (0.465, 0.015)). Returns
    ``pick_place_metrics`` and ``tower_metrics`` merged, plus ``finite``."""
    key = jax.random.PRNGKey(0) if key is None else key
    rollout = rollout or make_rollout(env, HORIZON)
    reset_task = jax.jit(jax.vmap(env.reset_task))
    k1, k2, k3, k4 = jax.random.split(key, 4)
    lay, state = start_states(env, tile(scripted_layouts(env), batch), k1, reset_task)
    final, out = run(rollout, state, [SCRIPTED] * batch, k2, PICK_PLACE_CHUNKS)
    metrics = pick_place_metrics(env, lay, final, out)
    spots = [(0.42 + 0.03 * i, -0.03 + 0.03 * j) for i in range(4) for j in range(4)]
    towers = [tower_layout(env, xy) for xy in spots]
    _, state = start_states(env, tile(towers, batch), k3, reset_task)
    steps = round(TOWER_SETTLE_S / env.dt) + round(TOWER_WINDOW_S / env.dt) + 1
    chunks = max(TOWER_CHUNKS, -(-steps // HORIZON))  # 5 at 80 ms, more at shorter steps
    _, out = run(rollout, state, [HOLD] * batch, k4, chunks)
    metrics.update(tower_metrics(env, out))
    metrics["finite"] = metrics["pick_place_finite"] and metrics["tower_finite"]
    return metrics
