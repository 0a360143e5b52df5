"""The package layout, read from the import statements of the source (no module is imported).

The project is layered, lowest first: run_contract < topology < bus < env_server < agent_node
< matrpo. The libraries below matrpo must be usable without the application (so that agents,
env servers and routers can be deployed and tested on their own), the run contract is the
ground floor every process shares, and only ``bus/`` may speak Zenoh or msgpack, so that the
wire format has a single owner. These tests parse every module with ``ast`` and look at every
``import`` / ``from ... import`` anywhere in the file: in functions, under ``if TYPE_CHECKING:``,
in ``try`` blocks; relative imports are resolved against the module's package.

``violations(root)`` is a plain function over a directory, so that the tests can run it both on
the repository and on a small planted tree that shows each rule can fail.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# The project packages, lowest layer first: a package may import itself and anything before it.
LAYERS = ("run_contract", "topology", "bus", "env_server", "agent_node", "matrpo")
APPLICATION = "matrpo"
LIBRARIES = tuple(p for p in LAYERS if p != APPLICATION)
GROUND_FLOOR = "run_contract"
WIRE_OWNER = "bus"
WIRE_LIBRARIES = ("zenoh", "msgpack")
# Scripts outside the packages that must not touch the wire either (tests are exempt: they play
# the hostile client and listen on the bus with raw zenoh on purpose).
SCRIPT_GLOBS = ("benchmarks/*.py", "results/**/*.py")

LIBRARY_IMPORTS_APP = "library imports the application"
GROUND_FLOOR_IMPORTS_UP = "run_contract imports a project package"
WIRE_OUTSIDE_BUS = "zenoh/msgpack outside bus/"
IMPORT_POINTS_UP = "import points up the layers"


@dataclass(frozen=True)
class Violation:
    """One import statement that breaks one rule, located by file (relative to root) and line."""

    rule: str
    path: str
    line: int
    statement: str
    detail: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.statement}  [{self.rule}: {self.detail}]"


def module_name(relative: Path) -> tuple[str, bool]:
    """The dotted module name of a file under the root, and whether it is a package."""
    parts = list(relative.with_suffix("").parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts.pop()
    return ".".join(parts), is_package


def imported_modules(node: ast.Import | ast.ImportFrom, module: str, is_package: bool) -> list[str]:
    """The absolute names an import statement reaches, relative imports resolved.

    A relative import that climbs above its top-level package (``from ..matrpo import y`` in
    ``bus/session.py``) fails at run time, but it still says which package the author meant to
    reach, so it is resolved against the root directory rather than ignored.
    """
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level == 0:
        return [node.module or ""]
    package = module.split(".") if is_package else module.split(".")[:-1]
    parts = package[: max(len(package) - (node.level - 1), 0)]
    if node.module:
        parts += node.module.split(".")
    if parts:
        return [".".join(parts)]
    return [alias.name for alias in node.names]  # `from .. import matrpo` at the root


def files_to_check(root: Path) -> list[Path]:
    """The project packages' modules and the benchmark and results scripts under root."""
    files = [f for package in LAYERS for f in sorted((root / package).rglob("*.py"))]
    for pattern in SCRIPT_GLOBS:
        files += sorted(root.glob(pattern))
    return files


def rules_broken(source: str, target: str) -> list[tuple[str, str]]:
    """(rule, detail) for each rule an import from top-level `source` of module `target` breaks."""
    top = target.split(".")[0]
    broken = []
    if source in LIBRARIES and top == APPLICATION:
        broken.append((LIBRARY_IMPORTS_APP, f"{source} -> {target}"))
    if source == GROUND_FLOOR and top in LAYERS and top != GROUND_FLOOR:
        broken.append((GROUND_FLOOR_IMPORTS_UP, f"{source} -> {target}"))
    if source != WIRE_OWNER and top in WIRE_LIBRARIES:
        broken.append((WIRE_OUTSIDE_BUS, f"{source} -> {target}"))
    if source in LAYERS and top in LAYERS and LAYERS.index(top) > LAYERS.index(source):
        broken.append((IMPORT_POINTS_UP, f"{source} -> {target}"))
    return broken


def violations(root: Path) -> list[Violation]:
    """Every import under root that breaks a layout rule; a file that does not parse is one too."""
    found = []
    for path in files_to_check(root):
        relative = path.relative_to(root)
        shown = relative.as_posix()
        source = path.read_text(encoding="utf-8")
        try:
            tree = ast.parse(source, filename=shown)
        except SyntaxError as error:
            found.append(Violation("unparsable", shown, error.lineno or 0, str(error.msg), ""))
            continue
        module, is_package = module_name(relative)
        top = relative.parts[0]
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            for target in imported_modules(node, module, is_package):
                for rule, detail in rules_broken(top, target):
                    found.append(Violation(rule, shown, node.lineno, ast.unparse(node), detail))
    return sorted(set(found), key=lambda v: (v.path, v.line, v.rule, v.detail))


def report(found: list[Violation], rule: str) -> str:
    """The violations of one rule, one per line, for an assertion message."""
    return "\n".join(str(v) for v in found if v.rule == rule)


# --- the repository -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def repository() -> list[Violation]:
    """The violations in the repository, computed once for all the rule tests."""
    return violations(ROOT)


def test_the_checker_sees_the_packages() -> None:
    """Guard against a vacuous pass: every layer is a package with modules under ROOT."""
    for package in LAYERS:
        assert (ROOT / package / "__init__.py").is_file(), f"{package}/ is not a package"
    assert len(files_to_check(ROOT)) > 2 * len(LAYERS)


def test_every_module_parses(repository: list[Violation]) -> None:
    """A module the checker cannot read would hide its imports."""
    assert not report(repository, "unparsable"), report(repository, "unparsable")


def test_libraries_do_not_import_the_application(repository: list[Violation]) -> None:
    """agent_node, env_server, topology, bus and run_contract never import matrpo."""
    assert not report(repository, LIBRARY_IMPORTS_APP), report(repository, LIBRARY_IMPORTS_APP)


def test_run_contract_is_the_ground_floor(repository: list[Violation]) -> None:
    """run_contract imports no other project package: every process can share it."""
    found = report(repository, GROUND_FLOOR_IMPORTS_UP)
    assert not found, found


def test_only_bus_speaks_zenoh_and_msgpack(repository: list[Violation]) -> None:
    """zenoh and msgpack appear only in bus/ (packages, benchmarks/*.py, results/*.py)."""
    assert not report(repository, WIRE_OUTSIDE_BUS), report(repository, WIRE_OUTSIDE_BUS)


def test_imports_point_down_the_layers(repository: list[Violation]) -> None:
    """run_contract < topology < bus < env_server < agent_node < matrpo: no import points up."""
    assert not report(repository, IMPORT_POINTS_UP), report(repository, IMPORT_POINTS_UP)


# --- the checker can fail -----------------------------------------------------------------------

# A minimal tree that keeps every rule: downward imports, relative imports (one climbing above
# agent_node/ to a lower package), TYPE_CHECKING imports, a name `zenoh` re-imported from bus,
# and the wire libraries in bus/ and tests/ only.
CLEAN_TREE = {
    "run_contract/__init__.py": "",
    "run_contract/config.py": "import json\nfrom .hyperparameters import UpdateConfig\n",
    "run_contract/hyperparameters.py": "UpdateConfig = object\n",
    "topology/__init__.py": "from .graph import Edge\n",
    "topology/graph.py": "from run_contract.config import json\nEdge = object\n",
    "bus/__init__.py": "from . import session\n",
    "bus/session.py": "import msgpack\nimport zenoh\n\nfrom topology import Edge\n",
    "env_server/__init__.py": "",
    "env_server/server.py": "from bus import session\nfrom run_contract import config\n",
    "agent_node/__init__.py": "",
    "agent_node/policy.py": "P = object\n",
    "agent_node/sub/__init__.py": "",
    "agent_node/sub/deep.py": "from ..policy import P\nfrom ...env_server import server\n",
    "agent_node/agent.py": (
        "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from env_server import server\n"
    ),
    "matrpo/__init__.py": "",
    "matrpo/launcher.py": "from agent_node import agent\nfrom bus.session import zenoh\n",
    "benchmarks/bench.py": "from agent_node import agent\n",
    "results/table.py": "from matrpo.launcher import agent\n",
    "tests/test_bus.py": "import msgpack\nimport zenoh\n",
}

# (file, planted code, rules it must break). Each planted line is unique in its file.
PLANTED = [
    (
        "bus/session.py",
        "\n\ndef late() -> None:\n    from matrpo.launcher import main\n",
        {LIBRARY_IMPORTS_APP, IMPORT_POINTS_UP},
    ),
    ("topology/graph.py", "from ..matrpo import y\n", {LIBRARY_IMPORTS_APP, IMPORT_POINTS_UP}),
    ("agent_node/sub/deep.py", "from ... import matrpo\n", {LIBRARY_IMPORTS_APP, IMPORT_POINTS_UP}),
    (
        "agent_node/agent.py",
        "    import matrpo.launcher as app\n",
        {LIBRARY_IMPORTS_APP, IMPORT_POINTS_UP},
    ),
    (
        "run_contract/config.py",
        "from agent_node import x\n",
        {GROUND_FLOOR_IMPORTS_UP, IMPORT_POINTS_UP},
    ),
    ("env_server/server.py", "import zenoh\n", {WIRE_OUTSIDE_BUS}),
    (
        "matrpo/launcher.py",
        "try:\n    import msgpack.ext\nexcept ImportError:\n    pass\n",
        {WIRE_OUTSIDE_BUS},
    ),
    ("benchmarks/bench.py", "import msgpack as mp\n", {WIRE_OUTSIDE_BUS}),
    ("results/table.py", "from zenoh import Config\n", {WIRE_OUTSIDE_BUS}),
    ("topology/graph.py", "from bus import session\n", {IMPORT_POINTS_UP}),
    ("env_server/server.py", "from agent_node.policy import P\n", {IMPORT_POINTS_UP}),
]


def write_tree(root: Path, files: dict[str, str]) -> None:
    """Write {relative path: source} under root."""
    for relative, source in files.items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(source, encoding="utf-8")


def planted_line(path: Path, code: str) -> int:
    """The line, within the file, of the import statement in a planted snippet."""
    wanted = next(s for s in code.splitlines() if s.strip().startswith(("import ", "from ")))
    lines = path.read_text(encoding="utf-8").splitlines()
    return lines.index(wanted) + 1


def test_the_clean_tree_is_clean(tmp_path: Path) -> None:
    """The fake tree alone breaks nothing, so what the next test finds is what it planted."""
    write_tree(tmp_path, CLEAN_TREE)
    assert violations(tmp_path) == []


def test_each_planted_import_is_reported_with_file_and_line(tmp_path: Path) -> None:
    """One violating import per rule (and per import form) is found where it was planted."""
    write_tree(tmp_path, CLEAN_TREE)
    for relative, code, _ in PLANTED:  # agent_node/agent.py's lands in its TYPE_CHECKING block
        with (tmp_path / relative).open("a", encoding="utf-8") as file:
            file.write(code)
    expected = {
        (rule, relative, planted_line(tmp_path / relative, code))
        for relative, code, rules in PLANTED
        for rule in rules
    }
    found = violations(tmp_path)
    assert {(v.rule, v.path, v.line) for v in found} == expected, "\n".join(map(str, found))
    for violation in found:
        assert str(violation).startswith(f"{violation.path}:{violation.line}: ")


@pytest.mark.parametrize(
    ("module", "is_package", "statement", "expected"),
    [
        ("bus.session", False, "from .keys import K", ["bus.keys"]),
        ("bus", True, "from .keys import K", ["bus.keys"]),
        ("bus", True, "from . import session", ["bus"]),
        ("agent_node.sub.deep", False, "from ..policy import P", ["agent_node.policy"]),
        ("bus.session", False, "from ..matrpo import y", ["matrpo"]),
        ("bus.session", False, "from .. import matrpo, topology", ["matrpo", "topology"]),
        ("bus.session", False, "import zenoh, msgpack.ext", ["zenoh", "msgpack.ext"]),
    ],
)
def test_relative_imports_resolve_against_the_package(
    module: str, is_package: bool, statement: str, expected: list[str]
) -> None:
    """Relative imports are read as Python reads them, and above the top package as the root."""
    node = ast.parse(statement).body[0]
    assert isinstance(node, ast.Import | ast.ImportFrom)
    assert imported_modules(node, module, is_package) == expected
