"""The layout of pvra_viz/: every import between its packages goes down the floors, no module
imports itself back through others, and no module is over 600 lines.

Data flows one way, from files to the browser (files -> kit / sample -> prediction -> metrics ->
viewer); FLOORS below writes that down. A "room" is a package of pvra_viz (``metrics``) or a
top-level module (``geometry``). A module may import from its own room and from rooms on lower
floors; an import of a room on the same floor or a higher one fails the test with the file, the
line and the import. Inside a room, siblings import each other freely, but never in a circle.

Every static import counts: ``import x``, ``from x import y``, relative imports, and imports inside
functions (a lazy import is still an arrow). ``importlib.import_module`` (the cli's subcommands,
``--pred module:Class`` plugins) is a string, not an arrow, and is not read.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "pvra_viz"
MAX_LINES = 600

# Lowest first. A room imports only rooms on floors below its own.
FLOORS: dict[int, tuple[str, ...]] = {
    0: ("pvra_viz",),                      # the package's own __init__.py: imports nothing
    1: ("geometry", "roles", "io", "open3d_threads", "markup", "allocator"),  # plain helpers: SE(3), role
                                           # colours, atomic writes, open3d on one thread, untrusted text in
                                           # markdown, malloc keeping freed image memory
    2: ("manifest", "kits"),               # output-folder manifests; CAD meshes + assembly specs
    3: ("datasets", "keypoints"),          # RGB-D samples; the keypoints of a part and their files
    4: ("models",),                        # the PVRA network: config, layers, targets, loss, checkpoints
    5: ("predictors", "figures"),          # poses from a sample (network, baselines, files); drawing them
    6: ("metrics",),                       # scores, Table 2, the evaluation and its reports
    7: ("training", "triage"),             # the trainer (validates through predictors + metrics); samples.csv rows
    8: ("analysis", "annotation"),         # the Evaluation view's analysis over triage's rows; Snap, depth
                                           # agreement and check-labels (predictors' refinement, metrics' MSSD)
    9: ("viewer",),                        # the viser app: imported by nothing but the commands
    10: ("commands",),                     # one module per pvra-viz subcommand
    11: ("cli",),                          # pvra-viz (imports its commands by name, at run time)
}
FLOOR_OF = {room: floor for floor, rooms in FLOORS.items() for room in rooms}


@dataclass(frozen=True)
class Import:
    """One static import of a pvra_viz module, where it is written."""

    source: str  # the importing module, e.g. pvra_viz.metrics.report
    target: str  # the imported module (the longest name that is a module of pvra_viz)
    path: Path
    line: int

    def where(self) -> str:
        return f"{self.path.relative_to(REPO)}:{self.line}"


def module_files(package: Path = PACKAGE) -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its __init__.py)."""
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = path.relative_to(package.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str:
    """``name`` as a module of the package: itself, else its longest prefix that is one
    (``pvra_viz.metrics.report.write_report`` -> ``pvra_viz.metrics.report``)."""
    while name not in modules and "." in name:
        name = name.rpartition(".")[0]
    return name


def imports_of(name: str, path: Path, modules: dict[str, Path], source: str | None = None) -> list[Import]:
    """The pvra_viz modules that module ``name`` imports, at any depth of its code (functions too)."""
    tree = ast.parse(path.read_text(encoding="utf-8") if source is None else source, filename=str(path))
    top = next(iter(modules)).split(".")[0] if modules else "pvra_viz"
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: level 1 is this module's package, 2 its parent, ...
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # ``from pvra_viz.models import preprocess`` imports the module pvra_viz.models.preprocess;
            # ``from pvra_viz.metrics.report import write_report`` the module pvra_viz.metrics.report.
            found += [(f"{module}.{a.name}" if f"{module}.{a.name}" in modules else module, node.lineno)
                      for a in node.names]
    return [Import(name, _resolve(target, modules), path, line) for target, line in found
            if target == top or target.startswith(top + ".")]


def room(module: str) -> str:
    """``pvra_viz.metrics.report`` -> ``metrics``; ``pvra_viz.geometry`` -> ``geometry``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def all_imports(modules: dict[str, Path]) -> list[Import]:
    return [imp for name, path in modules.items() for imp in imports_of(name, path, modules)]


def arrows_against_floors(imports: list[Import]) -> list[str]:
    """One line per import of a room that is not on a lower floor than the importer's."""
    bad = []
    for imp in imports:
        src, dst = room(imp.source), room(imp.target)
        if src == dst:
            continue
        if FLOOR_OF[dst] >= FLOOR_OF[src]:
            way = "up" if FLOOR_OF[dst] > FLOOR_OF[src] else "sideways"
            bad.append(f"{imp.where()}: {imp.source} ({src}, floor {FLOOR_OF[src]}) imports {imp.target} "
                       f"({dst}, floor {FLOOR_OF[dst]}): an arrow {way}")
    return bad


def import_circles(imports: list[Import]) -> list[str]:
    """Each group of modules that import each other round (a strongly connected component of the
    module graph), as one circle through it with the file and line of every arrow."""
    edges: dict[str, dict[str, Import]] = {}
    for imp in imports:
        if imp.target != imp.source:
            edges.setdefault(imp.source, {}).setdefault(imp.target, imp)
    # Tarjan's strongly connected components (iterative: no recursion limit to think about).
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []
    for start in sorted(edges):
        if start in index:
            continue
        work = [(start, iter(sorted(edges.get(start, {}))))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, {})))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.append(member)
                    if member == node:
                        break
                if len(group) > 1:
                    groups.append(sorted(group))
    out = []
    for group in groups:
        # The shortest way round from the group's first module back to it (breadth first).
        members, first = set(group), group[0]
        came_from: dict[str, Import] = {}
        queue, closing = [first], None
        while queue and closing is None:
            node = queue.pop(0)
            for target, imp in sorted(edges.get(node, {}).items()):
                if target == first:
                    closing = imp
                    break
                if target in members and target not in came_from:
                    came_from[target] = imp
                    queue.append(target)
        path = [closing]
        while path[0].source != first:
            path.insert(0, came_from[path[0].source])
        out.append(" -> ".join(f"{imp.source} ({imp.where()})" for imp in path) + f" -> {first}")
    return out


def test_every_package_and_top_level_module_has_a_floor():
    rooms = {room(name) for name in module_files()}
    missing = sorted(rooms - set(FLOOR_OF))
    assert not missing, f"put these in a floor of FLOORS (tests/test_layout.py): {', '.join(missing)}"


def test_no_import_goes_up_or_sideways():
    bad = arrows_against_floors(all_imports(module_files()))
    assert not bad, "imports against the floors (a room imports only rooms on lower floors):\n" + "\n".join(bad)


def test_no_import_circle():
    circles = import_circles(all_imports(module_files()))
    assert not circles, "modules that import each other round:\n" + "\n".join(circles)


def test_no_module_is_over_600_lines():
    long = [(len(path.read_text(encoding="utf-8").splitlines()), path) for path in module_files().values()]
    over = [f"{path.relative_to(REPO)}: {n} lines" for n, path in sorted(long, reverse=True) if n > MAX_LINES]
    assert not over, f"modules over {MAX_LINES} lines (usually two concerns):\n" + "\n".join(over)


# The walker itself, on made-up modules: it must see every kind of import, or the tests above
# would pass by not looking.
FAKE = {"pvra_viz": Path("pvra_viz/__init__.py"), "pvra_viz.geometry": Path("pvra_viz/geometry.py"),
        "pvra_viz.metrics": Path("pvra_viz/metrics/__init__.py"), "pvra_viz.metrics.errors": Path("pvra_viz/metrics/errors.py"),
        "pvra_viz.metrics.summary": Path("pvra_viz/metrics/summary.py"), "pvra_viz.models": Path("pvra_viz/models/__init__.py"),
        "pvra_viz.models.train": Path("pvra_viz/models/train.py")}

TRAIN_SOURCE = '''
import numpy
import pvra_viz.geometry
from .data import collate
from .. import geometry
from pvra_viz.metrics.errors import score_sample


def validate():
    import importlib

    importlib.import_module("pvra_viz.viewer")  # a string: not an arrow
    from ..metrics import summary
'''


@pytest.mark.parametrize("line, target", [(3, "pvra_viz.geometry"), (4, "pvra_viz.models"), (5, "pvra_viz.geometry"),
                                          (6, "pvra_viz.metrics.errors"), (13, "pvra_viz.metrics.summary")])
def test_the_walker_sees_plain_relative_and_lazy_imports(line, target):
    found = {(imp.line, imp.target) for imp in imports_of("pvra_viz.models.train", REPO / FAKE["pvra_viz.models.train"],
                                                          FAKE, TRAIN_SOURCE)}
    assert (line, target) in found
    assert not any(t.startswith("pvra_viz.viewer") or t == "numpy" for _, t in found)


def test_an_upward_import_and_a_circle_are_named_with_file_and_line():
    train = imports_of("pvra_viz.models.train", REPO / FAKE["pvra_viz.models.train"], FAKE, TRAIN_SOURCE)
    bad = arrows_against_floors(train)
    assert "pvra_viz/models/train.py:6: pvra_viz.models.train (models, floor 4) imports pvra_viz.metrics.errors" in bad[0]
    assert all("an arrow up" in line for line in bad) and len(bad) == 2  # errors (line 6) and summary (line 13)
    back = imports_of("pvra_viz.metrics.errors", REPO / FAKE["pvra_viz.metrics.errors"], FAKE,
                      "def f():\n    from pvra_viz.models import train\n")
    (circle,) = import_circles(train + back)
    assert circle == ("pvra_viz.metrics.errors (pvra_viz/metrics/errors.py:2) -> "
                      "pvra_viz.models.train (pvra_viz/models/train.py:6) -> pvra_viz.metrics.errors")
