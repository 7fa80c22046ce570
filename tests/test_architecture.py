"""The package layering of docs/ARCHITECTURE.md, checked on the imports themselves.

- ``protocol``, ``sim`` and ``interest_mgmt`` are pure libraries (sans-I/O): no sockets, no
  clocks, no asyncio, no threads or processes, and nothing from ``server`` or ``client``.
  ``protocol/transport.py`` (the sockets both ends share) and ``protocol/logs.py`` (the
  structured log both ends write) are the shared I/O edge; no pure module imports them.
- ``server`` and ``client`` are the two places that do I/O, and neither imports the other:
  what both need lives in ``protocol`` (or travels on the wire).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PURE = ("protocol", "sim", "interest_mgmt")
IO_EDGE = {"protocol/transport.py", "protocol/logs.py"}
#: Standard modules that read a clock, open sockets, wait or start processes. (threading is
#: not among them: a pure codec may keep per-thread scratch buffers, ``threading.local``, to
#: stay safe for callers that use threads; it starts none.)
IMPURE = {"asyncio", "socket", "time", "selectors", "subprocess", "multiprocessing", "signal",
          "uvloop"}


def _imports(path: Path) -> set[str]:
    """Every module a file imports (absolute names; relative ones resolved by the tree)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.level:  # relative: resolve against the file's package
                package = path.relative_to(ROOT).parent.parts[: len(
                    path.relative_to(ROOT).parent.parts) - node.level + 1]
                found.add("dve." + ".".join((*package, node.module)))
            else:
                found.add(node.module)
    return found


def _files(top: str) -> list[Path]:
    return sorted((ROOT / top).rglob("*.py"))


@pytest.mark.parametrize("top", PURE)
def test_pure_libraries_do_no_io_and_know_no_application(top: str) -> None:
    offences = []
    for path in _files(top):
        name = str(path.relative_to(ROOT))
        if name in IO_EDGE:
            continue
        for module in _imports(path):
            root = module.split(".")[0]
            if (root in IMPURE or module.startswith(("dve.server", "dve.client"))
                    or module in ("dve.protocol.transport", "dve.protocol.logs")):
                offences.append(f"{name} imports {module}")
    assert not offences, "\n".join(offences)


@pytest.mark.parametrize(("top", "other"), [("client", "dve.server"), ("server", "dve.client")])
def test_server_and_client_do_not_import_each_other(top: str, other: str) -> None:
    offences = [f"{path.relative_to(ROOT)} imports {module}" for path in _files(top)
                for module in _imports(path) if module == other or module.startswith(other + ".")]
    assert not offences, "\n".join(offences)


def test_the_dve_folder_holds_only_the_command_line_and_the_version() -> None:
    names = {path.name for path in (ROOT / "dve").glob("*.py")}
    assert all(name == "__init__.py" or name.startswith(("cli", "__main__", "extras"))
               for name in names), names
