"""The import graph: no circle in the package, bench/ or experiments/, counting imports
placed inside functions too, no private name imported across modules, and the layers:
the paper pipeline (dcsl_jax/paper) on top, the Config class at the bottom."""
import ast
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _modules(folder: str, package: bool) -> dict[str, Path]:
    """module name -> file: `dcsl_jax.agents.train` in the package, the file stem in a
    script folder (its scripts import each other by stem)."""
    out = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        if package:
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
        else:
            out[path.stem] = path
    return out


def _imports(path: Path, known: dict) -> list[tuple[str, list[str]]]:
    """(imported module, names) for every import statement anywhere in the file; `from
    a import b` counts as importing a.b where that is a module."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.append((sub, []) if sub in known else (node.module, [alias.name]))
    return [(name, names) for name, names in found if name in known]


def _graph(modules: dict) -> dict[str, set[str]]:
    return {name: {dep for dep, _ in _imports(path, modules) if dep != name}
            for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("folder,package", [("dcsl_jax", True), ("bench", False),
                                            ("experiments", False)])
def test_no_import_circle(folder, package):
    """Scripts are walked together with the package they import."""
    modules = {**_modules("dcsl_jax", True), **_modules(folder, package)}
    graph = _graph(modules)
    assert len(modules) > 3 and any(graph.values())      # the walk saw real imports
    assert _cycles(graph) == []


def test_no_private_name_is_imported_from_another_module():
    modules = _modules("dcsl_jax", True)
    crossings = [f"{path.relative_to(ROOT)}: {dep}.{name}"
                 for path in modules.values() for dep, names in _imports(path, modules)
                 for name in names if name.startswith("_")]
    assert crossings == []


def test_config_reads_no_method_table():
    """The Config class sits at the bottom of the house: config.py imports only the task
    table and the override parsing (a leaf); the method table is read where configs are made (presets.get_config), and the
    Config's default method is that table's default."""
    from dcsl_jax.config import Config
    from dcsl_jax.extraction.methods import DEFAULT_METHOD
    modules = _modules("dcsl_jax", True)
    deps = {dep for dep, _ in _imports(ROOT / "dcsl_jax/config.py", modules)}
    assert deps == {"dcsl_jax.tasks", "dcsl_jax.overrides"}
    assert Config().method == DEFAULT_METHOD


def test_the_paper_package_sits_on_top():
    """dcsl_jax/paper imports the package below it (agents/, extraction/, ...); of the
    package below, only cli.py imports it (to hand it the `paper` command line)."""
    modules = _modules("dcsl_jax", True)
    paper = {name for name in modules if name.startswith("dcsl_jax.paper")}
    importers = {name for name, path in modules.items() if name not in paper
                 and any(dep in paper for dep, _ in _imports(path, modules))}
    assert importers == {"dcsl_jax.cli"}
    below = {dep for name in paper for dep, _ in _imports(modules[name], modules)} - paper
    assert {"dcsl_jax.agents.stage", "dcsl_jax.extraction.stage"} <= below
    assert "dcsl_jax.cli" not in below


def test_every_import_of_the_package_names_a_module_that_exists():
    """A module of the package (or of a library) for every import in it, those inside
    functions included: no leftover of a script folder's imports by stem."""
    modules = _modules("dcsl_jax", True)
    unknown = []
    for path in modules.values():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module]
            else:
                continue
            for name in names:
                known = name in modules if name.startswith("dcsl_jax") else \
                    importlib.util.find_spec(name.split(".")[0]) is not None
                if not known:
                    unknown.append(f"{path.relative_to(ROOT)}: {name}")
    assert unknown == []
