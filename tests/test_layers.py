"""The import graph of gaphl is acyclic and layered (issue #16): module-level imports only, read with ast."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
SRC = ROOT / "src"

# the runner knows nothing of the robot: these may import only each other and the generic helpers
RUNNER = {"gaphl.pipeline", "gaphl.cli", "gaphl.fileio"}
ROBOT = {"gaphl.env", "gaphl.ppo", "gaphl.scene", "gaphl.camera", "gaphl.networks", "gaphl.rewards",
         "gaphl.terrain", "gaphl.evaluation", "gaphl.parallel", "gaphl.training_run"}
# the robot-side deploy runtime runs without JAX and without the training code
DEPLOY_RUNTIME = {"gaphl.deploy.runtime", "gaphl.deploy.bundle"}


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: pathlib.Path, name: str) -> set[str]:
    """gaphl modules imported at module level (not inside functions: those are lazy, optional paths)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("gaphl")}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            if base.startswith("gaphl"):
                out |= {f"{base}.{a.name}" for a in node.names} | {base}
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for p in SRC.joinpath("gaphl").rglob("*.py")}
    graph = {}
    for name, path in files.items():
        graph[name] = {m for m in _imports(path, name) if m in files and m != name}
    return graph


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


def test_runner_does_not_import_robot_code():
    graph = _graph()
    for start in RUNNER | {m for m in graph if m.startswith("gaphl.runner")}:
        bad = _reachable(graph, start) & ROBOT
        assert not bad, f"{start} imports robot code {sorted(bad)}"


def test_deploy_runtime_does_not_import_training_code():
    graph = _graph()
    for start in DEPLOY_RUNTIME:
        bad = _reachable(graph, start) & ROBOT
        assert not bad, f"{start} imports training code {sorted(bad)}"


def test_the_checker_sees_a_cycle():
    g = {"a": {"b"}, "b": {"a"}, "c": {"a"}}
    assert "a" in _reachable(g, "a") and "c" not in _reachable(g, "a")


def test_stage_files_and_the_env_step_stay_short():
    """Issue #16: every stage reads top to bottom in under 300 lines; GaphlEnv._step is under 40."""
    for stage in sorted((ROOT / "stages").glob("[0-9][0-9]_*.py")):
        n = len(stage.read_text().splitlines())
        assert n < 300, f"{stage.name} has {n} lines; move reusable logic into src/gaphl"
    tree = ast.parse((SRC / "gaphl" / "env.py").read_text())
    step = next(f for c in tree.body if isinstance(c, ast.ClassDef) and c.name == "GaphlEnv"
                for f in c.body if isinstance(f, ast.FunctionDef) and f.name == "_step")
    assert step.end_lineno - step.lineno + 1 < 40
