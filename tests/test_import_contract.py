"""The import contract: which room of the house may import which (checked on the source, by AST, without
importing anything), no import cycles among our modules, and the flight computer's import paths free of the
optional extras.

The rooms (one folder each, docs/layout.md):

- core (``companion/nav/``): the navigation math. Pure: numpy, scipy, filterpy, pymap3d, numba and side-effect-free
  standard library only; no clock, socket, file, logger, thread or process; nothing of ours outside itself.
- boundary (``companion/adapters/``, ``companion/proto/``): MAVLink, DataFlash, ULog, tracks, Zenoh, sd_notify,
  signing; the only unit conversions. The core and itself only.
- onboard (``companion/onboard/``, the recorder and its channels among them): what
  ``companion run`` loads on the flight computer. Never the simulator, the benches, the fuzzers, the analysis
  modules, the command line, or the ``[tools]`` extra (plotting, progress bars, MCAP reading, the peer filter).
- camera (``companion/camera/``): the camera worker; the flight rooms and itself.
- offline (``companion/record/``: replay, recovery): they drive the onboard code and may draw figures.
- ground (``companion/ground/``): the fleet viewer and router.
- analysis (``companion/analysis/``): experiments, validations, replay figures, data download, the demo; they alone
  of the product may import ``sitl``.
- cli (``companion/cli.py``): argparse, and everything else lazily. Nothing imports it.
- sitl, bench, fuzz: the mock autopilot, the benchmarks and the fuzz targets (not installed on the flight computer).
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCANNED = ("companion", "sitl", "bench", "fuzz")

# room → the modules in it (a name covers its submodules); the first room whose prefix matches wins (longest first).
MEMBERS: dict[str, tuple[str, ...]] = {
    "core": ("companion.nav",),
    "boundary": ("companion.adapters", "companion.proto"),
    # the package's __init__ and two stdlib-only helpers beside the onboard folder
    "onboard": ("companion", "companion.onboard", "companion.extras", "companion.outdir"),
    "camera": ("companion.camera",),
    "offline": ("companion.record",),
    "ground": ("companion.ground",),
    "analysis": ("companion.analysis",),
    "cli": ("companion.cli",),
    "sitl": ("sitl",),
    "bench": ("bench",),
    "fuzz": ("fuzz",),
}  # fmt: skip

# room → the rooms of ours it may import (itself included). No room may import "cli".
_FLIGHT = {"core", "boundary", "onboard"}
MAY_IMPORT: dict[str, frozenset[str]] = {
    "core": frozenset({"core"}),
    "boundary": frozenset({"core", "boundary"}),
    "onboard": frozenset(_FLIGHT),
    "camera": frozenset(_FLIGHT | {"camera"}),
    "offline": frozenset(_FLIGHT | {"camera", "offline", "analysis"}),  # replay → replay figures for --plot
    "ground": frozenset(_FLIGHT | {"ground"}),
    "analysis": frozenset(_FLIGHT | {"camera", "offline", "ground", "analysis", "sitl"}),
    "cli": frozenset(_FLIGHT | {"camera", "offline", "ground", "analysis"}),
    "sitl": frozenset(_FLIGHT | {"camera", "sitl"}),  # the simulator speaks through our adapters (tracks, zenoh)
    "bench": frozenset(_FLIGHT | {"camera", "offline", "ground", "analysis", "sitl", "bench"}),
    "fuzz": frozenset(_FLIGHT | {"camera", "offline", "sitl", "fuzz"}),
}

# The core's whole outside world: third-party math and the standard library's pure modules.
CORE_EXTERNAL = frozenset({
    "numpy", "scipy", "filterpy", "pymap3d", "numba",
    "__future__", "abc", "bisect", "cmath", "collections", "copy", "dataclasses", "enum", "functools", "heapq",
    "itertools", "math", "numbers", "operator", "types", "typing",
})  # fmt: skip

# Third-party packages only the [tools] / [test] extras install: the flight computer's rooms must not import them.
EXTRAS = frozenset({"matplotlib", "tqdm", "mcap", "pyins", "pandas", "hypothesis", "atheris", "pytest", "distributed",
                    "dask"})  # fmt: skip
NO_EXTRAS = frozenset({"core", "boundary", "onboard", "camera"})

# (module, imported top-level name) → why the exception is fine. Each must be a function-level import.
EXCEPTIONS: dict[tuple[str, str], str] = {
    ("companion.onboard.recording_channels", "mcap"):
        "recorded_outputs() reads a recording back for tests and the soak bench",
}

# Function-level imports in companion/ (a ratchet: they break heavy start-up, e.g. the CLI's subcommands, or the
# service's optional Zenoh and recorder, but each one hides a dependency from the module's head).
FUNCTION_LEVEL_BUDGET = 100


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the imported module, resolved (absolute)
    line: int
    in_function: bool


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def scan(root: Path, packages: Iterable[str] = SCANNED) -> tuple[set[str], list[Import]]:
    """Every module under ``root/<package>`` and every import statement in it (relative ones resolved; a script's
    import of a sibling file, as bench/ does, resolved to the sibling)."""
    files = {module_name(root, p): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}
    imports: list[Import] = []
    for mod, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]

        def visit(node: ast.AST, in_function: bool, mod: str = mod, package: str = package) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.Import | ast.ImportFrom):
                    for target in _targets(child, package, files):
                        imports.append(Import(mod, target, child.lineno, in_function))
                visit(child, in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda))

        visit(tree, False)
    return set(files), imports


def _targets(node: ast.Import | ast.ImportFrom, package: str, files: dict[str, Path]) -> list[str]:
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            parts = package.split(".")[: len(package.split(".")) - (node.level - 1)]
            base = ".".join([*parts, base] if base else parts)
        # `from pkg import sub` imports the submodule pkg.sub when there is one
        names = [base] + [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in files]
    sibling = package.split(".")[0] if package else ""
    out = []
    for n in names:
        if n not in files and sibling and f"{sibling}.{n}" in files and n.split(".")[0] not in SCANNED:
            n = f"{sibling}.{n}"  # bench/suite.py: `import camera` with bench/ on sys.path
        out.append(n)
    return out


def room_of(module: str, members: dict[str, tuple[str, ...]] = MEMBERS) -> str | None:
    best: tuple[int, str] | None = None
    for room, prefixes in members.items():
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[0]):
                best = (len(p), room)
    return best[1] if best else None


def violations(modules: set[str], imports: list[Import], members=MEMBERS, may_import=MAY_IMPORT,
               core_external=CORE_EXTERNAL, extras=EXTRAS, exceptions=EXCEPTIONS) -> list[str]:  # fmt: skip
    """Each import that breaks a rule, as one line naming the file, the line, the rule."""
    out = []
    for imp in imports:
        room = room_of(imp.module, members)
        assert room is not None, f"{imp.module} belongs to no room: add it to MEMBERS"
        top = imp.target.split(".")[0]
        where = f"{imp.module}:{imp.line} imports {imp.target}"
        ours = imp.target in modules or top in {p.split(".")[0] for ps in members.values() for p in ps}
        if (imp.module, top) in exceptions and imp.in_function:
            continue
        if ours:
            target_room = room_of(imp.target, members)
            if target_room == "cli" and room != "cli":
                out.append(f"{where}: nothing imports companion.cli (it imports the others)")
            elif target_room is not None and target_room not in may_import[room]:
                out.append(f"{where}: room {room!r} may import only {sorted(may_import[room])}, not {target_room!r}")
        elif room == "core" and top not in core_external:
            out.append(f"{where}: the core imports only {sorted(core_external)}")
        elif room in NO_EXTRAS and top in extras:
            out.append(f"{where}: {top} is an optional extra, not installed on the flight computer")
    return out


def cycles(imports: list[Import], prefix: str = "companion", top_level_only: bool = True) -> list[list[str]]:
    """The import cycles among modules under ``prefix`` (strongly connected components of more than one
    module, or a module importing itself)."""
    graph: dict[str, set[str]] = {}
    for imp in imports:
        if (top_level_only and imp.in_function) or imp.module == imp.target:
            continue
        if imp.module.split(".")[0] == prefix and imp.target.split(".")[0] == prefix:
            graph.setdefault(imp.module, set()).add(imp.target)
            graph.setdefault(imp.target, set())
    # Tarjan's algorithm, iterative (the graph is small, but recursion depth should not depend on it)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on_stack.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = len(index)
                stack.append(w)
                on_stack.add(w)
                work.append((w, iter(sorted(graph[w]))))
            elif w in on_stack:
                low[v] = min(low[v], index[w])
    return found


# Parent packages are imported by their children: an edge package → child is not a cycle.
def _without_parent_edges(imports: list[Import]) -> list[Import]:
    return [i for i in imports if not i.module.startswith(i.target + ".")]


@pytest.fixture(scope="module")
def project() -> tuple[set[str], list[Import]]:
    return scan(REPO)


def test_every_module_is_in_a_room(project) -> None:
    modules, _ = project
    assert [m for m in sorted(modules) if room_of(m) is None] == []


def test_the_rooms_keep_their_import_rules(project) -> None:
    modules, imports = project
    assert violations(modules, imports) == []


def test_no_import_cycles_among_companion_modules(project) -> None:
    _, imports = project
    assert cycles(_without_parent_edges(imports)) == []
    # Function-level imports are allowed where they defer heavy start-up, but not to hide a cycle.
    assert cycles(_without_parent_edges(imports), top_level_only=False) == []


def test_function_level_imports_do_not_grow(project) -> None:
    _, imports = project
    stmts = {(i.module, i.line) for i in imports if i.in_function and i.module.split(".")[0] == "companion"}
    assert len(stmts) <= FUNCTION_LEVEL_BUDGET, f"{len(stmts)} function-level imports in companion/"


def private_imports(root: Path, packages: Iterable[str] = SCANNED) -> list[str]:
    """``from module import _name`` between modules: a private name used by another module is an interface
    without the name of one."""
    out = []
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, ast.ImportFrom):
                    names = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                    if names:
                        out.append(f"{path.relative_to(root)}:{node.lineno} imports {', '.join(names)}")
    return out


def test_no_private_names_imported_across_modules() -> None:
    assert private_imports(REPO) == []


def _tree(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


def test_the_contract_bites(tmp_path: Path) -> None:
    """A tree with one wrong import per rule: each is reported, and the clean modules are not."""
    _tree(tmp_path, {
        "companion/__init__.py": "",
        "companion/cli.py": "import argparse\n",
        "companion/nav/__init__.py": "",
        "companion/nav/filter.py": "import numpy\nimport time\nfrom . import state\n",
        "companion/nav/state.py": "from companion.onboard.config import X\n",
        "companion/onboard/config.py": "from companion.onboard.service import Y\n",
        "companion/onboard/service.py": (
            "import logging\nfrom companion.onboard import config\n\n\ndef f():\n    import tqdm\n"
        ),
        "companion/onboard/gcs.py": "def g():\n    from companion.cli import main\n",
        "companion/onboard/recording.py": "import sitl.scenarios\n",
        "companion/analysis/experiment.py": "import sitl.scenarios\nimport matplotlib\n",
        "sitl/__init__.py": "",
        "sitl/scenarios.py": "from companion.nav.state import S\n",
    })  # fmt: skip
    modules, imports = scan(tmp_path, ("companion", "sitl"))
    found = violations(modules, imports)
    assert any(v.startswith("companion.nav.filter:2 imports time: the core imports only") for v in found), found
    starts = ("companion.nav.state:1 imports companion.onboard.config: room 'core'",
              "companion.onboard.service:6 imports tqdm: tqdm is an optional extra",
              "companion.onboard.recording:1 imports sitl.scenarios: room 'onboard'")
    assert all(any(v.startswith(s) for v in found) for s in starts), found
    assert any(v.startswith("companion.onboard.gcs:2 imports companion.cli: nothing imports") for v in found), found
    assert len(found) == 5, found  # numpy, logging onboard, the analysis module's sitl and matplotlib are allowed
    assert cycles(_without_parent_edges(imports)) == [["companion.onboard.config", "companion.onboard.service"]]
    assert private_imports(tmp_path, ("companion", "sitl")) == []
    _tree(tmp_path, {"sitl/render.py": "from companion.onboard.config import _apply\n"})
    assert private_imports(tmp_path, ("companion", "sitl")) == ["sitl/render.py:1 imports _apply"]
    # a cycle closed by a function-level import is one too
    _tree(tmp_path, {"companion/onboard/config.py": "def h():\n    from companion.onboard.service import Y\n"})
    modules, imports = scan(tmp_path, ("companion", "sitl"))
    assert cycles(_without_parent_edges(imports)) == []
    pair = ["companion.onboard.config", "companion.onboard.service"]
    assert cycles(_without_parent_edges(imports), top_level_only=False) == [pair]


def _imported_extras(code: str, env: dict[str, str] | None = None) -> list[str]:
    probe = (
        f"{code}; import sys; print(sorted({{m.split('.')[0] for m in sys.modules}} & "
        "{'matplotlib', 'tqdm', 'mcap', 'pyins', 'pandas', 'hypothesis', 'sitl', 'bench', 'fuzz', 'distributed', "
        "'dask'}))"
    )
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, env=env,
                         timeout=120, check=True)  # fmt: skip
    return eval(run.stdout.strip().splitlines()[-1])


def test_the_flight_computer_imports_none_of_the_extras() -> None:
    """What `companion run` and `companion camera` load, in a fresh interpreter: none of [tools] or the simulator."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    assert _imported_extras("import companion.onboard.service, companion.camera.worker, companion.cli", env) == []


def test_the_camera_configuration_loads_without_the_recorder() -> None:
    """The camera worker reads a TOML: that must not load foxglove (the service's recorder)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    probe = ("import companion.camera.config, sys; "
             "print('foxglove' in sys.modules, 'companion.onboard.config' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, env=env,
                         timeout=120, check=True)  # fmt: skip
    assert run.stdout.split() == ["False", "False"]


def test_every_folder_of_the_product_is_a_package():
    """setuptools' find_packages skips a folder without __init__.py: a non-editable install would lose that room."""
    for pkg in ("companion", "sitl"):
        missing = [str(d.relative_to(REPO)) for d in (REPO / pkg).rglob("*") if d.is_dir() and d.name != "__pycache__"
                   and any(d.glob("*.py")) and not (d / "__init__.py").exists()]  # fmt: skip
        assert missing == [], f"folders without __init__.py: {missing}"
