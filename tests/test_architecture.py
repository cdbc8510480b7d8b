"""The tree's plan, checked: every import in the packages (module level or inside a function) runs
downward through the rooms, and no module imports itself back through others.

Rooms, lowest first (a module may import its own room and the rooms below it):
protocols (the contracts) < companion.core (the pure algorithm) < companion.telemetry (what a run
publishes and records) < companion.mavlink (the vehicle link and the service) < sim (the simulated
vehicle and world) < companion.commands and companion.cli (the commands that compose them)."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
RANK = {
    "protocols": 0,
    "companion.core": 1,
    "companion.telemetry": 2,
    "companion.mavlink": 3,
    "sim": 4,
    "companion.commands": 5,
    "companion.cli": 5,
    "companion.__main__": 5,
    "companion": 5,
}


def modules() -> dict[str, pathlib.Path]:
    out = {}
    for pkg in ("companion", "sim", "protocols"):
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def room(name: str) -> str:
    for r in sorted(RANK, key=len, reverse=True):
        if name == r or name.startswith(r + "."):
            return r
    raise AssertionError(f"{name} is in no room")


def imports(mods: dict[str, pathlib.Path]) -> dict[str, set[str]]:
    """Every project module each module imports, wherever the import statement stands."""

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(resolve(a.name) for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    deps.add(full if full in mods else resolve(node.module))
        graph[name] = {d for d in deps if d and d != name and mods[d].name != "__init__.py"}
    return graph


def test_every_module_is_in_a_room_and_imports_only_downward():
    graph = imports(modules())
    upward = sorted(
        f"{m} ({room(m)}) imports {d} ({room(d)})"
        for m, deps in graph.items()
        for d in deps
        if RANK[room(d)] > RANK[room(m)]
    )
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_the_core_imports_nothing_of_the_mavlink_telemetry_or_sim_side():
    graph = imports(modules())
    bad = sorted(
        f"{m} imports {d}"
        for m, deps in graph.items()
        if room(m) == "companion.core"
        for d in deps
        if room(d) not in ("companion.core", "protocols")
    )
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    graph = imports(modules())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_the_checker_sees_a_planted_upward_import_and_cycle(tmp_path, monkeypatch):
    """The walk is not vacuous: a core module importing the service, and two modules importing each
    other, are both caught."""
    mods = modules()
    fake_core = tmp_path / "fake_core.py"
    fake_core.write_text("def f():\n    from companion.mavlink.service import CompanionService\n")
    fake_b = tmp_path / "fake_b.py"
    fake_b.write_text("import companion.core.fake_core\n")
    fake_core.write_text(fake_core.read_text() + "import companion.core.fake_b\n")
    mods = dict(mods, **{"companion.core.fake_core": fake_core, "companion.core.fake_b": fake_b})
    monkeypatch.setattr(__import__(__name__), "modules", lambda: mods)
    graph = imports(mods)
    assert "companion.mavlink.service" in graph["companion.core.fake_core"]
    assert "companion.core.fake_b" in graph["companion.core.fake_core"]
    assert "companion.core.fake_core" in graph["companion.core.fake_b"]
    for check in (test_every_module_is_in_a_room_and_imports_only_downward, test_no_import_cycles):
        try:
            check()
        except AssertionError:
            continue
        raise AssertionError(f"{check.__name__} missed the planted fault")


def test_the_mavlink_frame_layout_is_read_in_one_module():
    """protocols.mavlink_frames is the one reader of MAVLink frame headers and lengths: no other module
    tests a frame's magic byte (0xFD, 0xFE), uses the header lengths or resets pymavlink's parser
    buffer by hand."""
    import re

    pattern = re.compile(r"\b0x[fF][dDeE]\b|HEADER_LEN|buf_index|expected_length")
    owner = ROOT / "protocols" / "mavlink_frames.py"
    found = sorted(
        f"{path.relative_to(ROOT)}:{i}: {line.strip()}"
        for path in modules().values()
        if path != owner
        for i, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    )
    assert not found, "MAVLink frames read outside protocols/mavlink_frames.py:\n" + "\n".join(found)
    assert pattern.search(owner.read_text())  # the check looks for what the owner really contains


def test_no_dangling_string_statements():
    """A string literal standing alone as a statement after the first (a docstring) is text that
    was meant to continue the line above it, cut off by a line break outside parentheses: it is
    silently dropped. The whole tree, tests included."""
    found = []
    for f in sorted(ROOT.glob("*/**/*.py")):
        if "node_modules" in f.parts or ".venv" in f.parts:
            continue
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            body = getattr(node, "body", None)
            if not isinstance(body, list):
                continue
            for i, st in enumerate(body):
                if not (isinstance(st, ast.Expr) and isinstance(st.value, (ast.JoinedStr, ast.Constant))):
                    continue
                if isinstance(st.value, ast.JoinedStr) or (isinstance(st.value.value, str) and i > 0):
                    found.append(f"{f.relative_to(ROOT)}:{st.lineno}")
    assert not found, f"string statements that do nothing: {found}"


def test_core_functions_are_short():
    """The core reads as a list of named stages: no function (kernel, method or nested helper) in
    companion/core is longer than 80 lines, its decorators and docstring included."""
    long = []
    for f in sorted((ROOT / "companion" / "core").glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                start = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                n = (node.end_lineno or node.lineno) - start + 1
                if n > 80:
                    long.append(f"{f.name}:{node.name} ({n} lines)")
    assert not long, f"functions over 80 lines in companion/core: {long}"


def _is_kernel(node: ast.FunctionDef) -> bool:
    for d in node.decorator_list:
        f = d.func if isinstance(d, ast.Call) else d
        if isinstance(f, ast.Name) and f.id == "njit":
            return True
    return False


def test_kernels_take_few_arguments():
    """The numba kernels take named bundles (NamedTuples, small tuples), not long argument lists:
    none of companion/core/kernels.py or companion/core/vehicle.py (the vehicle model's step and
    rollout, a planner kernel too) takes more than seven parameters."""
    kernels = []
    for name in ("kernels.py", "vehicle.py"):
        src = (ROOT / "companion" / "core" / name).read_text(encoding="utf-8")
        kernels += [n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.FunctionDef) and _is_kernel(n)]
    assert len(kernels) > 30  # the checker sees the kernels of both
    wide = {n.name: len(n.args.args) for n in kernels if len(n.args.args) > 7}
    assert not wide, f"kernels with more than seven parameters: {wide}"
