"""The test command also lints: ruff on the whole tree, import-linter on the package boundaries,
and no file outside tests/ imports from tests/ or edits sys.path."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TESTS = ROOT / "tests"
SKIP = {".git", ".venv", "venv", "build", "dist", "runs", "__pycache__"}


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_ruff_check_is_clean() -> None:
    result = _run(sys.executable, "-m", "ruff", "check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_format_is_clean() -> None:
    result = _run(sys.executable, "-m", "ruff", "format", "--check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_import_contracts_are_kept() -> None:
    """bus_schema imports no other package; dso_service and load_agent never import each other."""
    exe = shutil.which("lint-imports")
    assert exe is not None, "import-linter is not installed (pip install -e '.[test]')"
    result = _run(exe, "--no-cache")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout, result.stdout


def _test_modules() -> set[str]:
    """Names a file could import tests/ code by: the package and each of its modules."""
    return {"tests"} | {p.stem for p in TESTS.glob("*.py") if p.stem != "__init__"}


def violations(source: str, test_modules: set[str]) -> list[str]:
    """What in ``source`` imports a tests/ module or touches sys.path (line: what)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        found += [f"{node.lineno}: imports {n}" for n in names if n.split(".")[0] in test_modules]
        if (
            isinstance(node, ast.Attribute)
            and node.attr == "path"
            and isinstance(node.value, ast.Name)
            and node.value.id == "sys"
        ):
            found.append(f"{node.lineno}: sys.path")
        if isinstance(node, ast.Attribute) and node.attr == "addsitedir":
            found.append(f"{node.lineno}: site.addsitedir")
    return found


def _sources_outside_tests() -> list[Path]:
    return [
        p
        for p in ROOT.rglob("*.py")
        if not (set(p.relative_to(ROOT).parts) & SKIP) and TESTS not in p.parents
    ]


def test_no_file_outside_tests_imports_tests_or_edits_sys_path() -> None:
    sources = _sources_outside_tests()
    assert any(p.parent.name == "load_agent" for p in sources), "the packages must be scanned"
    modules = _test_modules()
    bad = {
        str(p.relative_to(ROOT)): v
        for p in sources
        if (v := violations(p.read_text(encoding="utf-8"), modules))
    }
    assert not bad, bad


def test_the_lint_catches_what_it_names() -> None:
    modules = {"tests", "harness"}
    src = "import sys\nsys.path.insert(0, 'tests')\nfrom harness import run\nimport tests.x\n"
    assert sorted(violations(src, modules)) == [
        "2: sys.path",
        "3: imports harness",
        "4: imports tests.x",
    ]
    assert violations("import numpy\nfrom load_agent import cpo\n", modules) == []
