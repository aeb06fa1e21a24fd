"""The package's layering: imports only point down, and there are no import cycles.

Every ``import`` / ``from ... import`` of the source tree (at module level or inside a
function, by an AST walk; nothing is imported) is checked against ``LAYERS``: a module
may import modules of its own layer or below, never above; the module graph (same
layer included) has no cycle; ``pair_jax`` uses only ``envs_mjx``'s contract
(``envs_mjx``, ``envs_mjx.base``, ``envs_mjx.wrappers``, ``envs_mjx.physics``) and
``envs_mjx`` never imports ``pair_jax``. No module uses a private name (a leading
underscore) of another module: neither ``from m import _name`` nor ``m._name`` on an
imported module ``m``.
"""

from __future__ import annotations

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

LAYERS = [
    ("pair_jax.errors", "pair_jax.algorithms"),
    ("pair_jax.env_options", "pair_jax.sweep"),
    ("pair_jax.config",),
    ("pair_jax.presets", "pair_jax.hyper"),
    ("pair_jax.nets",),
    ("pair_jax.blocks",),
    ("pair_jax.trainers",),
    ("pair_jax.run",),
    ("pair_jax.cli", "pair_jax.render", "pair_jax.plotting"),
    ("pair_jax.__main__", "pair_jax"),
]
"""bottom to top: a module's layer is that of the longest prefix listed"""

ENV_CONTRACT = {"envs_mjx", "envs_mjx.base", "envs_mjx.wrappers", "envs_mjx.physics"}
"""the only envs_mjx modules that pair_jax may import"""


def layer_of(module: str) -> int:
    best, rank = -1, None
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best:
                best, rank = len(name), i
    if rank is None:
        raise KeyError(f"{module} is in no layer of tests/test_layers.py: add it there")
    return rank


def module_name(path: str) -> str:
    rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
    return rel[: -len(".__init__")] if rel.endswith(".__init__") else rel


def imports(path: str, package: str) -> set[str]:
    """Every module of ``package`` (or envs_mjx / pair_jax) that the file at ``path`` imports."""
    tree = ast.parse(open(path).read(), path)
    me = module_name(path)
    here = me if path.endswith("__init__.py") else me.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = here.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            subs = {f"{base}.{a.name}" for a in node.names}
            # ``from pair_jax.blocks import ppo`` imports the module pair_jax.blocks.ppo;
            # ``from pair_jax.config import X`` the module pair_jax.config
            out |= subs if subs & MODULES else {base}
    return {m for m in out if m.split(".")[0] in ("pair_jax", "envs_mjx")}


def _all_modules() -> set[str]:
    out = set()
    for package in ("pair_jax", "envs_mjx"):
        for dirpath, _, files in os.walk(os.path.join(ROOT, package)):
            out |= {module_name(os.path.join(dirpath, f)) for f in files if f.endswith(".py")}
    return out


def source_modules(package: str) -> dict[str, str]:
    found = {}
    for dirpath, _, files in os.walk(os.path.join(ROOT, package)):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(dirpath, f)
                found[module_name(path)] = path
    return found


def graph(package: str) -> dict[str, set[str]]:
    """``module -> the modules of the package it imports`` (names that are not modules,
    like ``from pair_jax.config import TrainConfig``'s ``...TrainConfig``, dropped)."""
    mods = source_modules(package)
    return {m: {i for i in imports(p, package) if i in mods and i != m}
            for m, p in mods.items()}


def upward_imports(g: dict[str, set[str]]) -> list[str]:
    return sorted(f"{m} (layer {layer_of(m)}) imports {i} (layer {layer_of(i)})"
                  for m, deps in g.items() for i in deps if layer_of(i) > layer_of(m))


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``g`` (each as the modules along it), by depth-first search."""
    found, state, stack = [], {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in sorted(g.get(m, ())):
            if state.get(d) == "open":
                found.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = "done"

    for m in sorted(g):
        if m not in state:
            visit(m)
    return found


MODULES = _all_modules()


def test_pair_jax_imports_only_point_down():
    g = graph("pair_jax")
    assert len(g) > 30, "the walk found too few modules"
    assert upward_imports(g) == []


def test_pair_jax_has_no_import_cycles():
    assert cycles(graph("pair_jax")) == []


def test_every_module_has_a_layer():
    for m in graph("pair_jax"):
        layer_of(m)


def test_pair_jax_uses_only_the_env_contract_and_envs_never_import_pair_jax():
    outside = set()
    for m, p in source_modules("pair_jax").items():
        outside |= {f"{m} -> {i}" for i in imports(p, "pair_jax")
                    if i.startswith("envs_mjx") and i not in ENV_CONTRACT
                    and i.rpartition(".")[0] not in ENV_CONTRACT - {"envs_mjx"}}
    assert sorted(outside) == []
    for m, p in source_modules("envs_mjx").items():
        assert not any(i.startswith("pair_jax") for i in imports(p, "envs_mjx")), m


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(source: str, me: str, modules: set[str]) -> list[str]:
    """The private names of other modules of ``modules`` that the module ``me`` (its
    ``source``) imports (``from m import _x``) or reads from an imported module (``m._x``,
    ``m`` bound by ``import m as m`` or ``from package import m``)."""
    tree = ast.parse(source)
    here = me.rpartition(".")[0]
    bound: dict[str, str] = {}  # local name -> module it is bound to
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name in modules:
                    bound[a.asname or a.name.split(".")[0]] = a.name if a.asname else \
                        a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = here.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            for a in node.names:
                full = f"{base}.{a.name}"
                if full in modules:
                    bound[a.asname or a.name] = full
                elif base in modules and base != me and _private(a.name):
                    found.append(f"{me} imports {base}.{a.name}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and \
                _private(node.attr) and bound.get(node.value.id, me) != me:
            found.append(f"{me} reads {bound[node.value.id]}.{node.attr}")
    return sorted(set(found))


def test_no_module_uses_a_private_name_of_another():
    found = []
    for package in ("pair_jax", "envs_mjx"):
        for m, p in source_modules(package).items():
            found += private_uses(open(p).read(), m, MODULES)
    assert found == []


def test_the_private_name_check_catches_both_forms():
    mods = {"pair_jax.run.compact", "pair_jax.run.portable", "pair_jax.run", "pair_jax.blocks",
            "pair_jax.blocks.sharding", "pair_jax"}
    src = ("from pair_jax.run.compact import _host, strip\n"
           "from pair_jax.blocks import sharding\n"
           "import pair_jax.run.compact as compact\n"
           "x = sharding._ACTIVE + compact._place + sharding.dotted + compact.__name__\n")
    assert private_uses(src, "pair_jax.run.portable", mods) == [
        "pair_jax.run.portable imports pair_jax.run.compact._host",
        "pair_jax.run.portable reads pair_jax.blocks.sharding._ACTIVE",
        "pair_jax.run.portable reads pair_jax.run.compact._place"]
    assert private_uses("from pair_jax.run.compact import strip as _strip\n",
                        "pair_jax.run.portable", mods) == []


def test_the_checks_catch_an_upward_import_and_a_cycle():
    # must fail on the shapes this test exists to prevent
    assert upward_imports({"pair_jax.blocks.ppo": {"pair_jax.trainers.phase"}}) == [
        "pair_jax.blocks.ppo (layer 5) imports pair_jax.trainers.phase (layer 6)"]
    loop = {"pair_jax.trainers.phase": {"pair_jax.trainers.awac"},
            "pair_jax.trainers.awac": {"pair_jax.trainers.phase"}}
    assert cycles(loop) == [["pair_jax.trainers.awac", "pair_jax.trainers.phase",
                             "pair_jax.trainers.awac"]]
    assert upward_imports({"pair_jax.trainers.phase": {"pair_jax.blocks.ppo"}}) == []
    with pytest.raises(KeyError, match="in no layer"):
        layer_of("pair_jax_other.thing")


def test_no_module_needs_scrolling_without_a_reason():
    """Modules over 500 lines say why at their top (in the docstring)."""
    long = []
    for package in ("pair_jax", "envs_mjx"):
        for m, p in source_modules(package).items():
            text = open(p).read()
            doc = ast.get_docstring(ast.parse(text)) or ""
            if text.count("\n") > 500 and "500 lines" not in doc:
                long.append(f"{m}: {text.count(chr(10))} lines")
    assert long == []


def defaulted_hp(source: str) -> list[str]:
    """Functions of ``source`` whose ``hp`` parameter has a default."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        a = node.args
        positional = a.posonlyargs + a.args
        defaults = dict(zip([p.arg for p in positional[len(positional) - len(a.defaults):]],
                            a.defaults))
        defaults.update({p.arg: d for p, d in zip(a.kwonlyargs, a.kw_defaults) if d})
        if "hp" in defaults:
            found.append(node.name)
    return found


def test_every_block_takes_its_numbers_as_a_required_argument():
    """One way into each block: no block's ``hp`` has a default (a call that forgets the
    numbers is a TypeError, not silently the config's unswept values); the config's
    numbers are made where a one-lane program is built (``trainer.hp``)."""
    found = [f"{m}.{f}" for m, p in source_modules("pair_jax").items()
             if m.startswith(("pair_jax.blocks", "pair_jax.trainers"))
             for f in defaulted_hp(open(p).read())]
    assert found == []
    assert defaulted_hp("def f(x, hp=None): ...\ndef g(x, *, hp=None): ...\n"
                        "def h(x, hp): ...") == ["f", "g"]
