"""Imports point down: the pure cores in `common` never import services, Zenoh, MCAP or
clocks-and-files modules of the services layer."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_CORES = {"zenoh", "mcap", "services", "socket", "subprocess"}
# The bus and message layers are allowed their own dependencies.
NOT_PURE = {"bus"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_common_cores_do_not_import_io_layers():
    offenders = []
    for path in sorted((ROOT / "common").rglob("*.py")):
        rel = path.relative_to(ROOT / "common")
        if rel.parts[0] in NOT_PURE or rel.stem in NOT_PURE:
            continue
        bad = _imports(path) & FORBIDDEN_IN_CORES
        if bad:
            offenders.append(f"{path.relative_to(ROOT)} imports {sorted(bad)}")
    assert not offenders, "pure cores must not do I/O:\n" + "\n".join(offenders)


def test_nothing_in_common_imports_services():
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "common").rglob("*.py")
                 if "services" in _imports(p)]
    assert not offenders, offenders
