"""The project installs under one import root: `slearn.shared` and `slearn.services`."""

import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_installed():
    conf = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {
        "slearn." + ".".join(init.parent.relative_to(REPO).parts)
        for top in ("shared", "services") for init in (REPO / top).rglob("__init__.py")
    }
    assert set(conf["packages"]) == folders
    assert conf["package-dir"] == {"slearn.shared": "shared", "slearn.services": "services"}


def _python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=60)


def test_imports_from_outside_the_checkout(tmp_path):
    ok = _python("import slearn.shared, slearn.services, slearn.services.cli", tmp_path)
    assert ok.returncode == 0, ok.stderr
    for bare in ("shared", "services"):
        out = _python(f"import {bare}", tmp_path)
        assert out.returncode != 0 and "ModuleNotFoundError" in out.stderr, (bare, out.stderr)
