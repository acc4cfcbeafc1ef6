"""The library is grouped by concern and layered (issues #16, #24): module-level and lazy
imports, read with ast."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
SRC = ROOT / "src"

# the groups of src/gaphl (docs/architecture.md, Layout) and the groups each may import (issue #24); a group
# always imports itself. gaphl.pipeline, the runner's entry point, belongs to the runner.
ALLOWED_IMPORTS = {
    "core": set(),  # small shared helpers: file and stage I/O, the CLI bridge, compile cache, quaternions
    "sim": {"core"},  # robot, terrain, scene, the env and its MDP terms
    "perception": {"sim", "core"},  # depth camera, dataset, U-Net
    "rl": {"sim", "core"},  # PPO, networks, checkpoints, recipes, the training loop
    # export (rl: networks, lazily); runtime: see DEPLOY_RUNTIME
    "deploy": {"perception", "rl", "sim", "core"},
    # the protocol, rollouts, figures, video, play
    "evaluation": {"deploy", "perception", "rl", "sim", "core"},
    "runner": {"core"},  # the cached stage runner knows nothing of the robot
}
# the robot-side deploy runtime runs without JAX and without the training code: at module
# level it reaches only these
DEPLOY_RUNTIME = {"gaphl.deploy.runtime", "gaphl.deploy.bundle"}
DEPLOY_RUNTIME_MAY_REACH = {"gaphl", "gaphl.deploy", "gaphl.deploy.bundle", "gaphl.core", "gaphl.core.fileio",
                            "gaphl.core.rotations", "gaphl.core.layout", "gaphl.sim", "gaphl.sim.control"}
# the one name each gaphl module is bound to where a file imports it as a module (issue #24, section 8); a
# module not listed is bound to its own name (``from gaphl.sim import scene``)
MODULE_ALIASES = {"gaphl.sim.terrain": "T", "gaphl.sim.robot.constants": "rc", "gaphl.sim.env": "env_lib",
                  "gaphl.sim.rewards": "R", "gaphl.sim.observations": "O", "gaphl.core.stage_io": "sio",
                  "gaphl.deploy.bundle": "B", "gaphl.evaluation.rollout": "er",
                  "gaphl.rl.training_run": "run",
                  "gaphl.pipeline": "pl"}


def group_of(module: str) -> str | None:
    """'gaphl.sim.env' -> 'sim'; the package root (empty) has none."""
    if module == "gaphl.pipeline":
        return "runner"
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: pathlib.Path, name: str, lazy: bool = False) -> set[str]:
    """gaphl modules imported at module level (with ``lazy``: inside functions too, the optional paths)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree) if lazy else tree.body:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("gaphl")}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level
                                                   + 1] + ([base] if base else []))
            if base.startswith("gaphl"):
                out |= {f"{base}.{a.name}" for a in node.names} | {base}
    return out


def _files() -> dict[str, pathlib.Path]:
    return {_module_name(p): p for p in SRC.joinpath("gaphl").rglob("*.py")}


def _graph(lazy: bool = False) -> dict[str, set[str]]:
    files = _files()
    return {name: {m for m in _imports(path, name, lazy) if m in files and m != name}
            for name, path in files.items()}


def _reachable(graph, start) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for m in graph.get(todo.pop(), ()):
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return seen


def test_import_graph_is_acyclic():
    graph = _graph()
    assert len(graph) > 30  # the walk found the package
    cycles = sorted(m for m in graph if m in _reachable(graph, m))
    assert not cycles, f"import cycles through {cycles}"


def test_every_module_lives_in_a_group():
    """One place per module: nothing beside the groups at the top of the package but the
    runner's entry point."""
    loose = sorted(m for m in _files() if group_of(m) not in ALLOWED_IMPORTS and m != "gaphl")
    assert not loose, f"modules outside the groups {sorted(ALLOWED_IMPORTS)}: {loose}"


def test_groups_import_only_the_groups_they_may():
    bad = sorted(f"{m} -> {d}" for m, deps in _graph(lazy=True).items() for d in deps
                 if group_of(d) not in {None, group_of(m)}
                 and group_of(d) not in ALLOWED_IMPORTS[group_of(m)])
    assert not bad, f"imports across groups that ALLOWED_IMPORTS does not allow: {bad}"


def test_runner_reaches_only_core():
    graph = _graph()
    for start in (m for m in graph if group_of(m) == "runner"):
        bad = {m for m in _reachable(graph, start) if group_of(m) not in {None, "runner", "core"}}
        assert not bad, f"{start} imports robot code {sorted(bad)}"


def test_deploy_runtime_does_not_import_training_code():
    graph = _graph()
    for start in DEPLOY_RUNTIME:
        bad = _reachable(graph, start) - DEPLOY_RUNTIME_MAY_REACH - DEPLOY_RUNTIME
        assert not bad, f"{start} imports {sorted(bad)} (JAX or training code) at module level"


def _module_bindings(path: pathlib.Path, modules: set[str]):
    """(module, local name) for every ``import gaphl.x as y`` / ``from gaphl.p import m
    [as y]`` of a module."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from ((a.name, a.asname) for a in node.names if a.name in modules and a.asname)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("gaphl") and not node.level:
            for a in node.names:
                if f"{node.module}.{a.name}" in modules:
                    yield f"{node.module}.{a.name}", a.asname or a.name


def test_one_name_per_module():
    """Issue #24, section 8: a module has one alias everywhere (MODULE_ALIASES, else its own name)."""
    modules = set(_files())
    wrong = set()
    for folder in ("src", "stages", "tests", "bench", "scripts"):
        for path in (ROOT / folder).rglob("*.py"):
            for module, local in _module_bindings(path, modules):
                if local != MODULE_ALIASES.get(module, module.rpartition(".")[2]):
                    wrong.add(f"{path.relative_to(ROOT)}: {module} as {local}")
    assert not wrong, f"expected the names of MODULE_ALIASES: {sorted(wrong)}"


def test_the_layer_table_names_every_group():
    assert {group_of(m) for m in _files()} - {None} == set(ALLOWED_IMPORTS)
    assert all(deps <= set(ALLOWED_IMPORTS) for deps in ALLOWED_IMPORTS.values())


def test_the_checker_sees_a_cycle():
    g = {"a": {"b"}, "b": {"a"}, "c": {"a"}}
    assert "a" in _reachable(g, "a") and "c" not in _reachable(g, "a")


def test_stage_files_and_the_env_step_stay_short():
    """Issue #24: every stage reads top to bottom in under 200 lines; GaphlEnv is under 300 lines and each
    link of its step chain (step, _pre_physics, _post_physics, _reset_done) under 40."""
    for stage in sorted((ROOT / "stages").glob("[0-9][0-9]_*.py")):
        n = len(stage.read_text().splitlines())
        assert n < 200, f"{stage.name} has {n} lines; move reusable logic into src/gaphl"
    tree = ast.parse((SRC / "gaphl" / "sim" / "env.py").read_text())
    env = next(c for c in tree.body if isinstance(c, ast.ClassDef) and c.name == "GaphlEnv")
    assert env.end_lineno - env.lineno + 1 < 300, "GaphlEnv: move a responsibility into its own sim/ module"
    chain = {f.name: f.end_lineno - f.lineno + 1 for f in env.body if isinstance(f, ast.FunctionDef)
             and f.name in ("step", "_pre_physics", "_post_physics", "_reset_done")}
    assert len(chain) == 4 and max(chain.values()) < 40, chain


def test_no_function_in_the_library_is_over_120_lines():
    """Issue #24: a function that does not fit on two screens is several functions."""
    long = []
    for path in sorted((SRC / "gaphl").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 120:
                    long.append(f"{path.relative_to(SRC)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long
