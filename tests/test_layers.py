"""The layers of docs/architecture.md hold in the code: every import in sfl_cli (those inside functions too)
goes to the importer's own layer or one below it, and no modules import each other in a circle. The layers
are read from the page's table, so the page and this test cannot drift apart."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "architecture.md"
ROW = re.compile(r"^\| (\d+) \|[^|]*\|(.*)\|$")


def layers() -> dict[str, int]:
    """Each path of the page's table ("sfl_cli/cli/" a folder, "sfl_cli/train.py" a file) -> its layer."""
    table = {}
    for line in PAGE.read_text().splitlines():
        match = ROW.match(line)
        if match:
            for path in re.findall(r"`([^`]+)`", match.group(2)):
                table[path] = int(match.group(1))
    return table


def module_files() -> dict[str, str]:
    """Dotted module name -> its file, relative to the repository ("sfl_cli/envs/__init__.py")."""
    files = {}
    for path in sorted((ROOT / "sfl_cli").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path.relative_to(ROOT).as_posix()
    return files


def imports() -> dict[str, dict[str, list[str]]]:
    """file -> {imported file: the names it takes} for every import of a module of sfl_cli."""
    files = module_files()
    graph = {}
    for module, file in files.items():
        package = module if file.endswith("__init__.py") else module.rpartition(".")[0]
        edges: dict[str, list[str]] = {}
        for node in ast.walk(ast.parse((ROOT / file).read_text())):
            if isinstance(node, ast.Import):
                named = [(alias.name, alias.name) for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(parent + ([node.module] if node.module else []))
                named = [(f"{base}.{alias.name}" if f"{base}.{alias.name}" in files else base, alias.name)
                         for alias in node.names]
            else:
                continue
            for target, name in named:
                if target in files and target != module:
                    edges.setdefault(files[target], []).append(name)
        graph[file] = edges
    return graph


def layer_of(file: str, table: dict[str, int]) -> int | None:
    """The layer of the longest path of the table that is `file` or a folder holding it."""
    held = [path for path in table if path == file or (path.endswith("/") and file.startswith(path))]
    return table[max(held, key=len)] if held else None


def circles(graph: dict[str, dict]) -> list[list[str]]:
    """The strongly connected components of more than one file (Tarjan's algorithm)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in graph[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while not component or component[-1] != node:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                found.append(sorted(component))

    for node in graph:
        if node not in index:
            visit(node)
    return found


def test_the_page_places_every_module_and_names_only_what_exists():
    table = layers()
    assert len(set(table.values())) >= 8, "the layer table of docs/architecture.md was not read"
    missing = [path for path in table if not (ROOT / path).exists()]
    assert not missing, f"docs/architecture.md's layers name paths that do not exist: {', '.join(missing)}"
    unplaced = [file for file in module_files().values() if layer_of(file, table) is None]
    assert not unplaced, (f"{', '.join(unplaced)}: in no layer of docs/architecture.md; add each to the row of "
                          f"the layer it belongs to")


def test_no_module_imports_a_higher_layer():
    table, graph = layers(), imports()
    upward = [f"{file} (layer {layer_of(file, table)}) imports {target} (layer {layer_of(target, table)}): "
              f"{', '.join(names)}"
              for file, edges in graph.items() for target, names in edges.items()
              if layer_of(target, table) > layer_of(file, table)]
    assert not upward, "imports against the layers of docs/architecture.md:\n" + "\n".join(upward)


def test_no_import_circles():
    graph = imports()
    found = circles(graph)
    ties = ["; ".join(f"{file} -> {target}: {', '.join(graph[file][target])}"
                      for file in component for target in graph[file] if target in component)
            for component in found]
    assert not found, "modules that import each other:\n" + "\n".join(ties)


def test_the_checks_see_a_circle_and_an_upward_import():
    """The checks against a made-up house: a -> b -> c -> a is one circle, d -> a runs up a layer."""
    graph = {"a": {"b": ["x"]}, "b": {"c": ["y"]}, "c": {"a": ["z"]}, "d": {"a": ["w"]}}
    assert circles(graph) == [["a", "b", "c"]]
    table = {"pkg/": 0, "pkg/a.py": 2, "pkg/inner/": 1}
    assert [layer_of(file, table) for file in ("pkg/a.py", "pkg/inner/b.py", "pkg/c.py", "other.py")] == [2, 1, 0, None]
    # the real graph reads imports made inside functions too (plugins' lazy loading is by strings, not imports)
    real = imports()
    assert "sfl_cli/host_loop.py" in real["sfl_cli/cli/training.py"]  # imported inside `_train`
    assert "sfl_cli/plugins.py" in real["sfl_cli/envs/__init__.py"]
    assert all(not target.startswith("sfl_cli/envs/") for target in real["sfl_cli/agents/networks.py"])
