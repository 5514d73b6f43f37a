"""The import directions of the README's Code map, read from every module's source.

An import inside a function counts too, except where a rule is about module-level imports only
(simulator code may be imported lazily by the glue that serves or builds it)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("daemon", "drivers", "policy")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[str, int, bool]]:
    """(imported module, line, at module level) for each import statement of `path`."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top = {id(n) for n in tree.body}
    # Imports under `if TYPE_CHECKING:` never run; they are annotations only.
    typing_only = {id(n) for node in tree.body if isinstance(node, ast.If)
                   and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
    found = []
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.module, node.lineno, id(node) in top))
            # `from drivers.sim import fakes` imports drivers.sim.fakes
            found += [(f"{node.module}.{a.name}", node.lineno, id(node) in top)
                      for a in node.names]
    return found


def _modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


# (importer package, imported package, module level only, why)
RULES = [
    ("policy", "daemon", False, "policy is pure: signal processing, learning, files"),
    ("policy", "drivers", False, "policy never knows a device"),
    ("drivers", "daemon", False, "drivers never know the daemon"),
    ("drivers", "policy", False, "drivers hold no control logic or learning"),
    ("daemon.core", "daemon.app", False, "the real-time core never depends on the application"),
    ("daemon.config", "daemon.core", False, "configuration is read by the core, not the reverse"),
    ("daemon.config", "daemon.app", False, "configuration is read by the app, not the reverse"),
    ("daemon.recording", "daemon.core", False, "recordings are written by the core"),
    ("daemon.recording", "daemon.app", False, "recordings are read by the app"),
    ("daemon.devices", "daemon.core", False, "the core is handed its devices"),
    ("daemon.devices", "daemon.app", False, "the app builds devices, not the reverse"),
]
SIMULATION = ("drivers.sim", "daemon.devices.simulated", "daemon.app.synthetic")


def _violations() -> list[str]:
    problems = []
    for path in _modules():
        me = _module_name(path)
        for target, line, top in _imports(path):
            where = f"{path.relative_to(ROOT)}:{line}: {me} imports {target}"
            for importer, imported, top_only, why in RULES:
                if _within(me, importer) and _within(target, imported) and (top or not top_only):
                    problems.append(f"{where} ({why})")
            # Real drivers never import a simulator; simulators may import codecs.
            if (_within(me, "drivers") and not _within(me, "drivers.sim")
                    and _within(target, "drivers.sim")):
                problems.append(f"{where} (a driver must not depend on its simulator)")
            # Simulator code is imported at module level only by simulation code itself and
            # the application around the daemon; the daemon's core and device registry import
            # it lazily, so a daemon configured for hardware never loads it.
            simulated = any(_within(target, s) for s in SIMULATION)
            allowed = any(_within(me, s) for s in (*SIMULATION, "daemon.app"))
            if simulated and top and not allowed:
                problems.append(f"{where} (simulator code only lazily, when configured)")
    return problems


def test_every_module_imports_only_in_the_directions_of_the_code_map() -> None:
    problems = _violations()
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize(("source", "expected"), [
    ("import daemon.core.runtime\n", "policy/x.py:1: policy.x imports daemon.core.runtime"),
    ("def f():\n    from drivers.base import DeviceError\n",
     "policy/x.py:2: policy.x imports drivers.base"),
])
def test_the_check_sees_top_level_and_lazy_imports(source: str, expected: str, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "policy").mkdir()
    (tmp_path / "policy" / "x.py").write_text(source)
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    problems = _violations()
    assert any(p.startswith(expected) for p in problems), problems
