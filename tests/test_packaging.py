"""opal as a wheel: pyproject.toml lists every package of the tree, and an installed wheel finds the data
files (catalogue, scenarios, reference values) that a checkout keeps in data/."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE = ("opal_cli", "stages", "simulator")


def _config() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as fh:
        return tomllib.load(fh)["tool"]["setuptools"]


def _tree_packages() -> set[str]:
    """Every folder of the code that Python imports as a package, and opal_data for data/ and each
    folder under it (what setuptools would warn about if left out)."""
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in CODE for p in (ROOT / top).rglob("__init__.py")}
    found |= {".".join(("opal_data", *d.relative_to(ROOT / "data").parts))
              for d in [ROOT / "data", *(p for p in (ROOT / "data").rglob("*") if p.is_dir())]}
    return {p for p in found if "__pycache__" not in p}


def test_pyproject_lists_every_package():
    cfg = _config()
    assert set(cfg["packages"]) == _tree_packages()
    assert cfg["package-dir"] == {"opal_data": "data"}
    for pkg in cfg["packages"]:
        if pkg.startswith("opal_data"):
            assert cfg["package-data"][pkg] == ["*.toml"], pkg
    # no data file of another kind that the patterns would leave out
    assert {p.suffix for p in (ROOT / "data").rglob("*") if p.is_file()} == {".toml"}


def test_the_version_the_artifacts_carry_is_the_package_version():
    from stages.artifacts import OPAL_VERSION

    with open(ROOT / "pyproject.toml", "rb") as fh:
        assert tomllib.load(fh)["project"]["version"] == OPAL_VERSION


def test_wheel_carries_the_data_files(tmp_path: Path):
    """Build a wheel offline (no build isolation: the test extras' setuptools) from a copy of the
    sources, check that it holds every data file, unpack it and run opal from the unpacked tree. Skipped
    where the environment's setuptools is older than the build backend pyproject asks for (the test
    extras and constraints.txt install one that is not)."""
    pytest.importorskip("setuptools", minversion="77", reason="the wheel is built offline with the installed "
                        "setuptools, and pyproject's build backend needs setuptools >= 77")
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for top in (*CODE, "data"):
        shutil.copytree(ROOT / top, src / top, ignore=shutil.ignore_patterns("__pycache__"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                        "-q", "-w", str(tmp_path / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = (tmp_path / "dist").glob("opal-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    data = {"opal_data/" + p.relative_to(ROOT / "data").as_posix() for p in (ROOT / "data").rglob("*.toml")}
    assert data and data <= names, sorted(data - names)
    code = {p.relative_to(ROOT).as_posix() for top in CODE for p in (ROOT / top).rglob("*.py")
            if "__pycache__" not in p.parts}
    assert code <= names, sorted(code - names)
    assert not any(n.startswith(("data/", "tests/")) for n in names)

    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    probe = ("import stages.data_files as d, simulator.scenario as s, stages.reproduce as r, simulator.catalogue as c;"
             "print(d.DATA_DIR); print(s.__file__); print(','.join(s.list_scenarios()));"
             "print(len(c.load_catalogue())); print(r.TARGETS_FILE.is_file())")
    env = {**os.environ, "PYTHONPATH": str(site)}
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=tmp_path, env=env,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    data_dir, module, scenarios, objects, targets = r.stdout.split("\n")[:5]
    assert data_dir == str(site / "opal_data") and module.startswith(str(site))
    assert set(scenarios.split(",")) == {p.stem for p in (ROOT / "data" / "scenarios").glob("*.toml")}
    assert int(objects) >= 10 and targets == "True"


def test_a_data_folder_counts_only_with_its_catalogue(tmp_path: Path):
    """Beside the packages, data/ is ours only if it holds objects.toml (another distribution's top-level
    ``data`` in site-packages is not); else opal_data/, the installed wheel's."""
    import runpy

    (tmp_path / "stages").mkdir()
    shutil.copy(ROOT / "stages" / "data_files.py", tmp_path / "stages" / "data_files.py")
    (tmp_path / "data").mkdir()
    (tmp_path / "opal_data").mkdir()
    (tmp_path / "opal_data" / "objects.toml").write_text("")
    got = runpy.run_path(str(tmp_path / "stages" / "data_files.py"))["DATA_DIR"]
    assert got == tmp_path.resolve() / "opal_data"
    (tmp_path / "data" / "objects.toml").write_text("")
    assert runpy.run_path(str(tmp_path / "stages" / "data_files.py"))["DATA_DIR"] == tmp_path.resolve() / "data"
