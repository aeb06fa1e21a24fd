"""The walk of a run's config: which functions receive a ``TrainConfig`` on the way
from ``pair_jax.run.loop.train`` (run by hand, not a test; issue 45's measure of how
far a reader follows ``cfg``).

    python -m tests.config_walk          # a tiny Push run of tests.test_train's shapes

A *stay* is a function of ``pair_jax`` that is called with a ``TrainConfig`` among its
arguments (each function counted once, however often it is called); its module is its
*room*; a *climb* is a stay called (through any chain of calls that carry no config)
from a stay of a module in a lower layer (``tests.test_layers.LAYERS``): the reader goes
back up the tree. Prints the stays in the order first reached, with their depth in the
walk, and the counts.
"""

from __future__ import annotations

import io
import sys
import tempfile

from pair_jax.config import TrainConfig
from tests.test_layers import layer_of


def walk(cfg: TrainConfig) -> tuple[list[tuple[str, str, int]], list[tuple[str, str]], list[str]]:
    """``(stays, climbs, path)`` of ``loop.train(cfg)``: stays as ``(module, function,
    depth)`` in the order first reached; climbs as ``(from, to)`` qualified names; the
    path: the module the config is in, each time it changes (calls and returns)."""
    from pair_jax.run import loop

    stays: dict[tuple[str, str], int] = {}
    climbs: list[tuple[str, str]] = []
    stack: list[tuple[str, str] | None] = []  # per frame: the stay it is, or None
    path: list[str] = []

    def enter(module: str) -> None:
        if not path or path[-1] != module:
            path.append(module)

    def carries(frame) -> bool:
        code = frame.f_code
        names = code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]
        return any(isinstance(frame.f_locals.get(n), TrainConfig) for n in names)

    def profile(frame, event, arg):
        if event == "call":
            module = frame.f_globals.get("__name__", "")
            me = None
            if module.startswith("pair_jax") and carries(frame):
                me = (module, frame.f_code.co_qualname)
                above = next((s for s in reversed(stack) if s is not None), None)
                if me not in stays:
                    stays[me] = sum(s is not None for s in stack)
                    if above is not None and layer_of(above[0]) < layer_of(module):
                        climbs.append((".".join(above), ".".join(me)))
                enter(module)
            stack.append(me)
        elif event == "return" and stack:
            if stack.pop() is not None:
                above = next((s for s in reversed(stack) if s is not None), None)
                if above is not None:
                    enter(above[0])

    sys.setprofile(profile)
    try:
        loop.train(cfg, out=io.StringIO())
    finally:
        sys.setprofile(None)
    return [(m, f, d) for (m, f), d in stays.items()], climbs, path


def main() -> None:
    from tests.test_train import tiny_push

    algo = sys.argv[1] if len(sys.argv) > 1 else "ppo"
    with tempfile.TemporaryDirectory() as root:
        cfg = tiny_push(root, **{"run.total_env_steps": 2 * 64})
        if algo != "ppo":
            from tests.test_phase import tiny_line
            import envs_mjx
            from tests.probe_env import LineReach
            envs_mjx.registry.setdefault("line_reach", LineReach)
            cfg = tiny_line(root, algo=algo, **{"run.total_env_steps": 2 * 128})
        stays, climbs, path = walk(cfg)
    for module, fn, depth in stays:
        print(f"{'  ' * depth}{module}.{fn}")
    ups = sum(layer_of(b) > layer_of(a) for a, b in zip(path, path[1:]))
    print(f"{len(stays)} functions in {len({m for m, _, _ in stays})} modules, "
          f"{len(climbs)} calls up a layer" + "".join(f"\n  {a} -> {b}" for a, b in climbs))
    print(f"path of the config: {len(path)} stays in {len(set(path))} rooms, "
          f"{len(path) - len(set(path))} returns, {ups} climbs back up a layer")
    print("  " + " > ".join(m.removeprefix("pair_jax.") for m in path))


if __name__ == "__main__":
    main()
