"""The package's rooms, checked from its source with `ast` (nothing is imported):

- no import cycle among the package's modules;
- no module imports another module's private (underscore) name;
- protocol/ (the contract) imports no hub/, agent/ or tools/ module and no torch;
- hub/ (the world) imports no agent/ (learners), no tools/ (CLI, workflows) and no torch;
- agent/ (the learners) imports no hub/ and no tools/;
- tools/ stacks in levels (TOOLS_LEVELS): its root helpers, then the recording, diagnose and
  swarm sub-packages, then learn, then experiment, then the fronts (cli, forkserver, bench);
  nothing imports a part of a higher level, and at most a dozen modules sit at its top.

What counts as an edge: every `import` and `from ... import` anywhere in a file, at module
level, inside functions and under `if TYPE_CHECKING`, because a function-level import runs
too (only later), and a cycle through one still means two modules that cannot be understood,
tested or moved apart. `from pkg import name` is an edge to `pkg.name` when that is a module,
else to `pkg`. Importing `a.b.c` also runs the packages `a` and `a.b`; those `__init__` edges
are left out, since every module would otherwise import its own package and the package
`__init__`s here hold no imports of their own that could close a cycle (they are walked like
any other module, so one that did would show). Names in strings (`importlib.import_module`
of tools/cli.py's COMMANDS, `python -m` command lines) are not imports and do not count.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("hub", "agent", "protocol", "tools", "scenarios", "experiments")


def _modules() -> dict[str, Path]:
    """skycell.<room>.<...> -> its file, for every module under the rooms."""
    out = {}
    for room in ROOMS:
        for path in sorted((ROOT / room).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = ["skycell", *rel.parts]
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, str | None, int]]:
    """(module imported, name taken from it or None, line) for every import in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((alias.name, None, node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.extend((mod, alias.name, node.lineno) for alias in node.names)
    return out


def _graph() -> dict[str, dict[str, int]]:
    """module -> {package module it imports: first line}."""
    graph: dict[str, dict[str, int]] = {}
    for name, path in MODULES.items():
        edges: dict[str, int] = {}
        for mod, attr, line in _imports(name, path):
            target = f"{mod}.{attr}" if attr and f"{mod}.{attr}" in MODULES else mod
            if target in MODULES and target != name:
                edges.setdefault(target, line)
        graph[name] = edges
    return graph


def _cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_the_walk_sees_the_package():
    """The walk finds the modules and the edges it is meant to judge (else every check below
    would pass on nothing)."""
    graph = _graph()
    assert {"skycell.hub.process", "skycell.agent.process", "skycell.tools.cli"} <= set(graph)
    assert "skycell.protocol.messages" in graph["skycell.agent.process"]
    assert "skycell.tools.args" in graph["skycell.tools.cli"]
    # a function-level import is an edge too
    assert "skycell.hub.process" in graph["skycell.tools.swarm.processes"]
    assert _cycles({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}) == [
        ["a", "b", "c"]
    ]


def test_no_import_cycle():
    graph = _graph()
    described = [
        " -> ".join(f"{m} (line {graph[m][n]})" for m, n in zip(c, [*c[1:], c[0]], strict=True))
        if all(n in graph[m] for m, n in zip(c, [*c[1:], c[0]], strict=True))
        else ", ".join(c)
        for c in _cycles(graph)
    ]
    assert not described, "import cycles among:\n" + "\n".join(described)


def test_no_private_name_imported_from_another_module():
    bad = []
    for name, path in MODULES.items():
        for mod, attr, line in _imports(name, path):
            if not mod.startswith("skycell.") or mod == name:
                continue
            private = [p for p in mod.split(".") if p.startswith("_") and p != "__init__"]
            if (attr and attr.startswith("_")) or private:
                rel = path.relative_to(ROOT)
                bad.append(f"{rel}:{line} imports {attr or mod} from {mod}")
    assert not bad, "\n".join(bad)


def _forbidden(room: str, banned: tuple[str, ...]) -> list[str]:
    bad = []
    for name, path in MODULES.items():
        if not name.startswith(f"skycell.{room}.") and name != f"skycell.{room}":
            continue
        for mod, attr, line in _imports(name, path):
            full = f"{mod}.{attr}" if attr else mod
            for b in banned:
                if mod == b or mod.startswith(b + ".") or full == b:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {full}")
    return bad


def test_protocol_imports_only_itself():
    bad = _forbidden("protocol", ("skycell.hub", "skycell.agent", "skycell.tools", "torch"))
    assert not bad, "protocol/ is the contract both sides import:\n" + "\n".join(bad)


def test_hub_knows_no_learning_and_no_cli():
    bad = _forbidden("hub", ("skycell.agent", "skycell.tools", "torch"))
    assert not bad, "hub/ must import no agent/, tools/ or torch:\n" + "\n".join(bad)


def test_agent_never_reaches_into_hub_or_tools():
    bad = _forbidden("agent", ("skycell.hub", "skycell.tools"))
    assert not bad, "agent/ must import no hub/ or tools/:\n" + "\n".join(bad)


def test_rules_catch_what_they_forbid(tmp_path):
    """The checks themselves: a forbidden import, a private one and a cycle in source they
    are shown are found (the rules above hold because nothing matched, not because the
    matcher cannot match)."""
    src = tmp_path / "m.py"
    src.write_text(
        "def f():\n    from skycell.hub.world import World\n"
        "from skycell.tools.cli import _private\nimport torch\n"
    )
    found = _imports("skycell.agent.m", src)
    assert ("skycell.hub.world", "World", 2) in found
    assert ("skycell.tools.cli", "_private", 3) in found
    assert ("torch", None, 4) in found
    rel = tmp_path / "pkg" / "__init__.py"
    rel.parent.mkdir()
    rel.write_text("from .world import x\nfrom .. import config\n")
    assert _imports("skycell.hub", rel) == [
        ("skycell.hub.world", "x", 1),
        ("skycell", "config", 2),
    ]


# tools/, bottom to top: a module may import its own level and those below, never above
TOOLS_LEVELS = (
    ("scenario", "args", "progress", "summary", "pipe", "interrupted"),
    ("recording", "diagnose", "swarm"),
    ("learn",),
    ("experiment",),
    ("cli", "forkserver", "bench", "pettingzoo_env"),
)
TOOLS_TOP_MAX = 12


def _tools_part(module: str) -> str | None:
    """The part of tools/ a module belongs to: its sub-package, or its own name at the top."""
    parts = module.split(".")
    if parts[:2] != ["skycell", "tools"] or len(parts) < 3:
        return None
    return parts[2]


def _tools_level(module: str) -> int | None:
    part = _tools_part(module)
    for level, names in enumerate(TOOLS_LEVELS):
        if part in names:
            return level
    return None


def test_tools_stacks_in_levels():
    graph = _graph()
    tools = [m for m in graph if _tools_part(m) is not None]
    unplaced = sorted(m for m in tools if _tools_level(m) is None)
    assert not unplaced, f"put these in a level of TOOLS_LEVELS: {unplaced}"
    bad = []
    for m in tools:
        for target, line in graph[m].items():
            lt = _tools_level(target)
            if lt is not None and lt > _tools_level(m):
                bad.append(f"{MODULES[m].relative_to(ROOT)}:{line} imports {target} (level {lt})")
    assert not bad, "tools/ imports upward:\n" + "\n".join(bad)
    top = sorted(p.stem for p in (ROOT / "tools").glob("*.py") if p.stem != "__init__")
    assert len(top) <= TOOLS_TOP_MAX, f"{len(top)} modules at tools/'s top: {top}"
    assert {"swarm", "learn", "experiment", "recording", "diagnose"} <= {
        p.parent.name for p in (ROOT / "tools").glob("*/__init__.py")
    }


def test_the_tools_rule_catches_an_upward_import():
    assert _tools_level("skycell.tools.swarm.up") < _tools_level("skycell.tools.learn.train")
    assert _tools_level("skycell.tools.experiment.runner") > _tools_level(
        "skycell.tools.learn.train"
    )
    assert _tools_level("skycell.tools.cli") == len(TOOLS_LEVELS) - 1
    assert _tools_level("skycell.hub.world") is None and _tools_part("skycell.tools") is None
