"""The package's import graph, read from the source with ast (every import, at module level or inside a
function): no cycles, data flows one way core (rpod/) -> rpod.train -> rpod.export -> rpod.sil, and only
`python -m rpod` imports the CLI."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"rpod": "rpod", "rpod.train": "train", "rpod.export": "export", "rpod.sil": "sil"}
STAGE_RANK = {"rpod": 0, "rpod.train": 1, "rpod.export": 2, "rpod.sil": 3}
CLI = {"rpod.cli", "rpod.__main__"}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg, folder in FOLDERS.items():
        for f in sorted((ROOT / folder).glob("*.py")):
            mods[pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"] = f
    return mods


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The package modules `name` imports; `from pkg import sub` counts as importing pkg.sub."""
    package = name if path.stem == "__init__" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                parent = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(parent + ([node.module] if node.module else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        found.update(t for t in targets if t in MODULES and t != name)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _stage(name: str) -> str:
    parts = name.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 and ".".join(parts[:2]) in STAGE_RANK else "rpod"


def test_the_walker_sees_the_package():
    # guards against a walker that finds nothing and so passes everything below
    assert {"rpod.cli", "rpod.plant", "rpod.train.ppo", "rpod.export.codegen", "rpod.sil.run"} <= set(MODULES)
    assert "rpod.export.onnx_graph" in GRAPH["rpod.export.codegen"]  # a relative import
    assert "rpod.train.checkpoint" in GRAPH["rpod.train.ppo"]
    assert "rpod.sil.pipeline" in GRAPH["rpod.cli"]  # a lazy import inside a function


def test_no_import_cycles():
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for n in sorted(GRAPH[m]):
            if state.get(n) == 1:
                pytest.fail("import cycle: " + " -> ".join(path[path.index(n):] + [m, n]))
            if n not in state:
                visit(n, path + [m])
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m, [])


@pytest.mark.parametrize("name", sorted(set(MODULES) - CLI))
def test_stages_import_only_earlier_stages_and_never_the_cli(name):
    rank = STAGE_RANK[_stage(name)]
    for dep in GRAPH[name]:
        assert dep not in CLI, f"{name} imports {dep}"
        assert STAGE_RANK[_stage(dep)] <= rank, f"{name} ({_stage(name)}) imports the later stage {dep}"
