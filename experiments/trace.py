"""Where a policy goes: each episode's achieved goal (AntMaze: the torso's xy) every
``--every`` steps of the deterministic policy, on a named task or on fresh tasks.

Usage:
  python experiments/trace.py experiments/results/antmaze-fig7/ckpt/pair.seed2.pair --task hard
  python experiments/trace.py RUN_OR_FILE [RUN_OR_FILE ...] --episodes 8 --every 25 --csv trace.csv

Each argument is a run directory or a portable file (``pair-jax export``); its first lane
is traced. What ``pair-jax evaluate`` reports as a number (success, ``ended/travel``),
this shows as a path: where the episodes go and where they stop. A row per episode and
step (steps past an episode's end left out) goes to ``--csv``. ``--values X,Y ...`` prints
the critic's sparse-reward value ``V_s`` of the first traced start toward each goal given
(the same start, its goal replaced): how far along a route the critic still sees success.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def load(path: str):
    """``(trainer, params, meta)`` of ``path``'s first lane: what ``trace`` and
    ``reduce_task`` read (loaded once for both)."""
    from pair_jax.run.ckpt import load as ckpt_load

    trainer, params, meta = ckpt_load.load_policy(path)
    return trainer, trainer.seed_state(params, 0), meta


def _starts(env, rng, episodes: int, task: str | None):
    """``(start states [E], key)``: what ``trace``, ``reduce_task`` and ``route_values``
    start from for one ``seed``'s key (the same starts for all three), and the key left."""
    import jax

    from pair_jax.blocks.evaluate import start_states

    k_reset, rest = jax.random.split(rng)
    return start_states(env, k_reset, episodes, task), rest


def trace(policy, task: str | None, episodes: int, seed: int = 3):
    """``(goals [E, G], lengths [E], solved [E], achieved [T + 1, E, G], env_steps)`` of the
    deterministic ``policy`` (``load``): ``achieved[t]`` after ``t`` steps."""
    import jax
    import jax.numpy as jnp

    from pair_jax.blocks.evaluate import play

    trainer, params, meta = policy
    env, steps = trainer.env, trainer.env.episode_length

    def run(params, rng):
        state, k_run = _starts(env, rng, episodes, task)
        solved, length, walk = play(env, trainer.nets, params, state, k_run, steps,
                                    record=lambda s: s.info["achieved_goal"])
        first = state.info["achieved_goal"][None]
        return state.info["goal"], length, solved, jnp.concatenate([first, walk])

    out = jax.device_get(jax.jit(run)(params, jax.random.PRNGKey(seed)))
    return (*out, int(meta["env_steps"]))


def reduce_task(policy, task: str | None, episodes: int, seed: int = 3,
                composition: str | None = None) -> dict:
    """What task reduction makes of the traced tasks (the same starts as ``trace`` with
    ``seed``; a PAIR-style run's ``policy``): the critic's value ``V_s`` of each start for
    its goal, the CEM's sub-goal and its composed score (``blocks.reduction.search_subgoal``,
    the run's own settings, ``composition`` in place of the run's if given), and whether
    the policy's two-segment execution toward it reaches the goal."""
    import dataclasses

    import jax

    from pair_jax.blocks import reduction
    from pair_jax.errors import ConfigError

    trainer, p, _ = policy
    if not hasattr(trainer, "value_fn"):
        raise ConfigError(f"--reduction: a {trainer.cfg.algo} run has no task reduction; "
                          "trace a PAIR-style run's file")
    env, cfg = trainer.env, trainer.cfg.pair.reduction
    if composition is not None:
        cfg = dataclasses.replace(cfg, composition=composition)
    value_fn, act_fn = trainer.value_fn(p), trainer.act_fn(p)

    def run(rng):
        states, k_search = _starts(env, rng, episodes, task)

        def one(s, k):
            k_cem, k_exec = jax.random.split(k)
            sub, score = reduction.search_subgoal(env, value_fn, s, s.info["goal"], k_cem, cfg,
                                                  trainer.hp)
            res = reduction.execute_reduction(env, act_fn, env.snapshot(s), sub, s.info["goal"],
                                              k_exec, cfg.horizon or env.episode_length)
            return sub, score, res.reached_subgoal, res.success

        sub, score, reached, success = jax.vmap(one)(states, jax.random.split(k_search, episodes))
        return {"value": value_fn(states.obs), "subgoal": sub, "score": score,
                "reached_subgoal": reached, "success": success}

    return jax.device_get(jax.jit(run)(jax.random.PRNGKey(seed)))


def route_values(policy, task: str | None, goals, episodes: int, seed: int = 3):
    """The critic's sparse value ``V_s`` of ``trace``'s first start (the same ``episodes``
    and ``seed``) toward each of ``goals [K, G]``, ``[K]`` (``blocks.reduction.with_goal``)."""
    import jax
    import jax.numpy as jnp

    from pair_jax.blocks.reduction import with_goal

    trainer, params, _ = policy
    env = trainer.env

    def run(rng, goals):
        first = jax.tree.map(lambda x: x[0], _starts(env, rng, episodes, task)[0])
        states = jax.vmap(lambda g: with_goal(env, first, g))(goals)
        return trainer.nets.values(params, states.obs)[1]

    goals = jnp.asarray(goals, jnp.float32)
    return jax.device_get(jax.jit(run)(jax.random.PRNGKey(seed), goals))


def _goal(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a goal is numbers joined by ',' (3,0)")


def print_reduction(red: dict, shown: int) -> None:
    n = len(red["value"])
    print(f"  reduction: value of the task {_numbers(red['value'][:shown])}; CEM sub-goals "
          + " ".join("(" + ", ".join(f"{float(x):.1f}" for x in g) + ")"
                     for g in red["subgoal"][:shown])
          + f", composed scores {_numbers(red['score'][:shown])}; sub-goal reached "
          f"{int(red['reached_subgoal'].sum())} of {n}, goal reached {int(red['success'].sum())}"
          f" of {n}")


def _numbers(xs) -> str:
    return "[" + ", ".join(f"{float(x):.3f}" for x in xs) + "]"


def rows(name: str, goals, lengths, solved, achieved) -> list[dict]:
    """One row per episode and step up to its end."""
    out = []
    for e in range(len(lengths)):
        for t in range(int(lengths[e]) + 1):
            out.append({"source": name, "episode": e, "t": t, "solved": int(solved[e]),
                        "length": int(lengths[e]),
                        **{f"goal_{i}": float(g) for i, g in enumerate(goals[e])},
                        **{f"achieved_{i}": float(a) for i, a in enumerate(achieved[t, e])}})
    return out


def print_table(name: str, goals, lengths, solved, achieved, every: int, shown: int,
                env_steps: int) -> None:
    shown = min(shown, len(lengths))
    print(f"{name} at {env_steps:,} env steps: goal {tuple(round(float(g), 2) for g in goals[0])}"
          f"{'' if (goals == goals[0]).all() else ' (first episode)'}, solved "
          f"{int(solved.sum())} of {len(solved)}, lengths {[int(n) for n in lengths[:shown]]}")
    for t in range(0, achieved.shape[0], every):
        cells = [("(" + ", ".join(f"{float(a):5.1f}" for a in achieved[t, e]) + ")")
                 if t <= lengths[e] else "ended" for e in range(shown)]
        print(f"  t={t:4d}  " + "  ".join(f"{c:>14}" for c in cells))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="+", help="run directories or portable files")
    p.add_argument("--task", default=None, help="a named task of the env (e.g. 'hard'); "
                   "default: fresh tasks")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--every", type=int, default=50, help="steps between printed positions")
    p.add_argument("--shown", type=int, default=4, help="episodes printed (all go to --csv)")
    p.add_argument("--seed", type=int, default=3, help="seed of the starts and the env")
    p.add_argument("--csv", default="", help="write every step's row here")
    p.add_argument("--reduction", action="store_true",
                   help="also what task reduction makes of these tasks: the critic's value, "
                        "the CEM's sub-goal and score, the reduced execution (PAIR-style runs)")
    from pair_jax.config import COMPOSITIONS

    p.add_argument("--composition", choices=COMPOSITIONS, default=None,
                   help="with --reduction: compose the two values this way instead of the "
                        "run's (product: the paper's, min: the authors' code)")
    p.add_argument("--values", nargs="+", type=_goal, default=(), metavar="X,Y",
                   help="also the critic's value of the first start toward each of these "
                        "goals (a route's points)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for field in ("episodes", "every", "shown"):
        if getattr(args, field) < 1:
            print(f"error: --{field} must be >= 1", file=sys.stderr)
            return 2
    from pair_jax.errors import ConfigError
    from pair_jax.run.ckpt import CheckpointError

    table = []
    for path in args.paths:
        name = os.path.basename(os.path.normpath(path))
        try:
            policy = load(path)
            goals, lengths, solved, achieved, env_steps = trace(policy, args.task,
                                                                args.episodes, args.seed)
            print_table(name, goals, lengths, solved, achieved, args.every, args.shown,
                        env_steps)
            if args.reduction:
                print_reduction(reduce_task(policy, args.task, args.episodes, args.seed,
                                            args.composition), args.shown)
            if args.values:
                dims = {len(g) for g in args.values}
                if dims != {goals.shape[-1]}:
                    raise ConfigError(f"--values: goals of {goals.shape[-1]} numbers here, "
                                      f"given {sorted(dims)}")
                vs = route_values(policy, args.task, args.values, args.episodes, args.seed)
                print("  values of the first start: " + ", ".join(
                    f"{float(v):.3f} at ({', '.join(f'{x:g}' for x in g)})"
                    for g, v in zip(args.values, vs)))
        except (ConfigError, CheckpointError, KeyError) as e:
            print(f"error: {path}: {e}", file=sys.stderr)
            return 2
        table += rows(name, goals, lengths, solved, achieved)
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(table[0]))
            writer.writeheader()
            writer.writerows(table)
        print(f"wrote {args.csv} ({len(table)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
