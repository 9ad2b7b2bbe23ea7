"""What imports what: no module of algos/utils or algos/tasks imports a script (by its source, and
when imported afresh), their imports form no cycle, and utils.naming (read by bench/ to name
settings) and the task wrappers stay light: no torch."""

import ast
import json
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT, SUBPROCESS_TIMEOUT_S

ALGOS_DIR = REPO_ROOT / "algos"
PACKAGES = ("utils", "tasks")


def scripts() -> set:
    """The scripts of algos/: every module there that is not a package (the six, evaluate.py, any later one)."""
    return {path.stem for path in ALGOS_DIR.glob("*.py")}


def modules() -> dict:
    """{"utils.run": its path, ..., "utils": utils/__init__.py, ...}: the modules of the packages."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ALGOS_DIR / package).glob("*.py")):
            found[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return found


def imports(name: str, path) -> set:
    """Every module the source of `name` imports, anywhere in it (at the top or inside a function):
    `import a.b` -> a.b; `from a import b` -> a and a.b; relative imports resolved."""
    package = name if path.stem == "__init__" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            found.add(base)
            found |= {f"{base}.{alias.name}" for alias in node.names}
    return found


def test_no_module_imports_a_script():
    found = {name: sorted(target for target in imports(name, path) if target.split(".")[0] in scripts())
             for name, path in modules().items()}
    assert {name: targets for name, targets in found.items() if targets} == {}
    # nor loads one by its file
    for name, path in modules().items():
        assert "spec_from_file_location" not in path.read_text() and "import_module" not in path.read_text(), name


def assert_no_cycle(graph: dict):
    """A depth-first walk of {module: the modules it imports}: an AssertionError naming the first cycle."""
    done, path = set(), []

    def visit(node):
        if node in path:
            raise AssertionError("import cycle: " + " -> ".join(path[path.index(node):] + [node]))
        if node in done:
            return
        path.append(node)
        for target in sorted(graph[node]):
            visit(target)
        path.pop()
        done.add(node)

    for node in sorted(graph):
        visit(node)


def test_the_imports_form_no_cycle():
    graph = {name: {target for target in imports(name, path) if target in modules() and target != name}
             for name, path in modules().items()}
    assert any(graph.values())  # the graph is read: utils.run imports utils.checks, for one
    assert "utils.checks" in graph["utils.run"]
    assert_no_cycle(graph)
    # the walk finds one where there is one
    with pytest.raises(AssertionError, match="import cycle: a -> b -> a"):
        assert_no_cycle({"a": {"b"}, "b": {"a"}})


def bench_modules() -> dict:
    """{"bench.plots.plot": its path, ..., "bench.plots": plots/__init__.py, ...}: every module of bench/."""
    found = {}
    for path in sorted((REPO_ROOT / "bench").rglob("*.py")):
        parts = path.relative_to(REPO_ROOT).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def test_bench_imports_its_modules_as_bench_and_forms_no_cycle():
    """bench/ is laid out by what it does (sweep, tuning, plots, peers, speed, experiments); its modules
    import each other as bench.<folder>.<module>, never a sibling by its bare name, and in no cycle
    (the tuner imports its report, the report only what both share)."""
    found = bench_modules()
    siblings = {path.stem for path in (REPO_ROOT / "bench").rglob("*.py")} - {"__init__"}
    graph = {}
    for name, path in found.items():
        targets = imports(name, path)
        assert not {t.split(".")[0] for t in targets} & siblings, (name, targets & siblings)
        graph[name] = {t for t in targets if t in found and t != name and not found[t].stem == "__init__"}
    assert "bench.tuning.report" in graph["bench.tuning.tune"] and "bench.tuning.study" in graph["bench.tuning.report"]
    assert "bench.plots.runs" in graph["bench.plots.stats"]
    assert_no_cycle(graph)


# Imports each module afresh (the packages' modules dropped from sys.modules first) and reports the
# scripts and whether torch are loaded after it; utils.naming and tasks.* first, before anything loads torch.
FRESH_IMPORTS = """
import importlib, json, sys
names, scripts = json.loads(sys.argv[1]), set(json.loads(sys.argv[2]))
report = {}
for name in names:
    for key in [key for key in sys.modules if key.split(".")[0] in ("utils", "tasks")]:
        del sys.modules[key]
    importlib.import_module(name)
    report[name] = {"scripts": sorted(key for key in sys.modules if key.split(".")[0] in scripts),
                    "torch": "torch" in sys.modules}
print(json.dumps(report))
"""


def test_importing_a_module_afresh_loads_no_script():
    light = ["utils.naming", "tasks.stochastic", "tasks.risky", "tasks", "utils", "utils.checks"]
    names = light + sorted(set(modules()) - set(light))
    proc = subprocess.run([sys.executable, "-c", FRESH_IMPORTS, json.dumps(names), json.dumps(sorted(scripts()))],
                          cwd=ALGOS_DIR, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(report) == set(modules())
    assert {name: r["scripts"] for name, r in report.items() if r["scripts"]} == {}
    assert {name: r["torch"] for name, r in report.items() if name in light} == {name: False for name in light}
