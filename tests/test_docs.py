"""The commands of the README and its docs/ pages: every one parses, the cheap ones run.

Each command of a ```bash block in ``README.md`` and ``docs/*.md`` is checked the way
its program reads it: ``make`` targets against the Makefile (``ENV`` and ``ARGS`` of
``make train`` through the train parser), ``pair-jax train`` and ``python -m pair_jax
train`` through ``cli.train_config`` (the flags, the env, the preset), the other
subcommands' flags against their ``--help``, ``experiments/run.py`` (and
``experiments/gpu_job.sh``) through the runner's parser and its experiment names,
``benchmarks/*.py`` through each script's ``build_parser``, and scripts by their path. A
command no rule knows fails the test, so a new kind of command needs a rule here. The
README's links to docs/ pages must resolve, and every docs/ page must be linked.
"""

from __future__ import annotations

import contextlib
import glob
import importlib.util
import io
import os
import re
import shlex
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGES = ["README.md"] + sorted(os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "docs", "*.md")))
EXTERNAL = {"tensorboard"}  # other programs a page shows; only their presence in the text is checked
ASSIGNMENT = re.compile(r"^[A-Z_][A-Z0-9_]*=")


def commands(page: str) -> list[str]:
    """The shell commands of a page's ```bash blocks: continuations joined, comments and
    blank lines dropped, ``a && b`` and ``a; b`` split."""
    text = open(os.path.join(ROOT, page)).read()
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"(^|\s)#.*$", "", line).strip()
            out += [c.strip() for c in re.split(r"&&|;(?=\s)", line) if c.strip()]
    return out


ALL = [(page, c) for page in PAGES for c in commands(page)]


def _load(path: str, name: str):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, path))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _words(command: str) -> list[str]:
    """The command's words without leading ``VAR=value`` assignments, optional ``[...]``
    parts kept as plain words and shell variables replaced by sample values."""
    words = shlex.split(command.replace("[", " ").replace("]", " "))
    while words and ASSIGNMENT.match(words[0]):
        words.pop(0)
    # shell variables stand for a host's values: an index ($i) or a folder ($OUT)
    return [("0" if w == "$i" else "/tmp/docs-out") if w.startswith("$") else w for w in words]


def _help_text(argv: list[str]) -> str:
    from pair_jax import cli

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as exit_:
        cli.main(argv + ["--help"])
    assert exit_.value.code in (0, None), argv
    return buf.getvalue()


def _check_train(args: list[str]) -> None:
    from pair_jax import cli

    if "..." in args:  # an elided command line: the subcommand is all it names
        return
    if "--help" in args:
        assert "--run.total-env-steps" in _help_text(["train"] + [a for a in args if a != "--help"])
        return
    cli.train_config(args)


def _check_pair_jax(args: list[str]) -> None:
    from pair_jax import cli

    assert args and args[0] in cli.COMMANDS, f"unknown subcommand {args[:1]}"
    if args[0] == "train":
        _check_train(args[1:])
        return
    help_text = _help_text(args[:1])
    for flag in (a.split("=")[0] for a in args[1:] if a.startswith("-")):
        assert flag in help_text, f"`pair-jax {args[0]}` has no flag {flag}"


def _check_runner(args: list[str]) -> None:
    runner = _load("experiments/run.py", "docs_experiments_run")
    extra = args[args.index("--") + 1:] if "--" in args else []
    own = args[:args.index("--")] if "--" in args else args
    ns = runner.build_parser().parse_args(own)
    if ns.list:
        return
    assert ns.experiment in runner.EXPERIMENTS, f"unknown experiment {ns.experiment!r}"
    exp = runner.EXPERIMENTS[ns.experiment]
    for run in ns.runs or ():
        assert run in {r.label for r in exp.runs}, f"{ns.experiment} has no run {run!r}"
    if extra:
        _check_train(["--env", exp.env, "--scale", ns.scale] + extra)


def _check_make(args: list[str], command: str) -> None:
    makefile = open(os.path.join(ROOT, "Makefile")).read()
    phony = re.search(r"^\.PHONY:(.*)$", makefile, re.M).group(1).split()
    targets = [a for a in args if "=" not in a]
    variables = dict(a.split("=", 1) for a in args if "=" in a)
    assert targets and all(t in phony for t in targets), f"{command!r}: not a make target"
    if "train" in targets:
        _check_train(["--env", variables.get("ENV", "push")] + shlex.split(variables.get("ARGS", "")))


def check(command: str) -> None:
    """One documented command, read as its program reads it (AssertionError or the
    program's own error otherwise)."""
    words = _words(command)
    program, args = words[0], words[1:]
    if program in ("python", "python3") or program.endswith("/python"):
        if args[:2] == ["-m", "pair_jax"]:
            _check_pair_jax(args[2:])
            return
        script = args[0]
        assert os.path.exists(os.path.join(ROOT, script)), f"{script} does not exist"
        if script == "experiments/run.py":
            _check_runner(args[1:])
        elif script.startswith("benchmarks/"):
            module = _load(script, "docs_" + os.path.basename(script)[:-3])
            module.build_parser().parse_args(args[1:])
        elif script == "experiments/trace.py":  # the files it traces exist
            ns = _load(script, "docs_trace").build_parser().parse_args(args[1:])
            for path in ns.paths:
                assert os.path.exists(os.path.join(ROOT, path)), f"{path} does not exist"
        elif script == "experiments/collect.py":  # its experiment is the runner's
            ns = _load(script, "docs_collect").build_parser().parse_args(args[1:])
            runner = _load("experiments/run.py", "docs_experiments_run")
            assert ns.experiment in runner.EXPERIMENTS, f"no experiment {ns.experiment}"
        else:
            raise AssertionError(f"no rule for the script {script}")
    elif program in ("pair-jax", ".venv/bin/pair-jax"):
        _check_pair_jax(args)
    elif program == "make":
        _check_make(args, command)
    elif program in ("bash", "source"):
        assert os.path.exists(os.path.join(ROOT, args[0])), f"{args[0]} does not exist"
        if args[0] == "experiments/gpu_job.sh":
            _check_runner(args[1:])
    elif program in EXTERNAL:
        return
    else:
        raise AssertionError(f"no rule for {command!r}: add one to tests/test_docs.py")


@pytest.mark.parametrize("page,command", ALL, ids=[f"{p}:{c[:60]}" for p, c in ALL])
def test_documented_command_parses(page, command):
    check(command)


def test_the_checker_refuses_what_does_not_parse():
    from pair_jax.errors import ConfigError

    for bad in ("make trian ENV=push", "pair-jax evaluate runs/x --no-such-flag",
                "python experiments/run.py no-such-experiment",
                "python -m pair_jax frobnicate", "curl example.com"):
        with pytest.raises(AssertionError):
            check(bad)
    with pytest.raises(ConfigError):
        check("make train ENV=no-such-env")
    with pytest.raises(Exception):  # tyro's one-line UsageError
        check('make train ENV=push ARGS="--ppo.no-such-field 3"')


def test_the_readme_is_short_and_links_every_page():
    readme = open(os.path.join(ROOT, "README.md")).read()
    assert len(readme.splitlines()) < 250
    links = set(re.findall(r"\]\((docs/[^)]+\.md)\)", readme))
    pages = {p for p in PAGES if p.startswith("docs/")}
    assert links <= pages, f"broken links: {sorted(links - pages)}"
    assert pages <= links, f"pages the README does not link: {sorted(pages - links)}"


def test_the_cheap_commands_run():
    from pair_jax import cli

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli.main(["--help"]) == 0
    assert all(name in buf.getvalue() for name in cli.COMMANDS)
    runner = _load("experiments/run.py", "docs_experiments_run")
    with contextlib.redirect_stdout(io.StringIO()) as listing:
        assert runner.main(["--list"]) == 0
    assert all(name in listing.getvalue() for name in runner.EXPERIMENTS)
