"""The package as users install it: a wheel, in a fresh virtual environment, outside the checkout.

The wheel is built from a copy of the checkout (``python -m build --wheel``), checked to
hold every source and data file of every mapped package folder, and installed
into a new venv. So that the test takes seconds rather than a reinstall of
torch, the new venv sees the already installed third-party distributions
through a folder of links (pvbench's own editable install left out), and pip
resolves the wheel's declared dependencies against them: a dependency missing
from pyproject.toml fails the install or the commands. The commands then run
from a folder outside the checkout.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA_SUFFIXES = {".py", ".json", ".ply", ".xml"}

pytestmark = pytest.mark.slow


def _run(cmd: list[str], cwd: Path, env: dict | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


def _expected_files() -> set[str]:
    """Every tracked source / data file of each mapped package, as its path inside the wheel."""
    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    tracked = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()
    out = set()
    for name, folder in mapping.items():
        prefix = name.replace(".", "/")
        for f in tracked:
            p = Path(f)
            if p.parts[0] == folder and p.suffix in DATA_SUFFIXES:
                rel = Path(*p.parts[1:])
                # a folder mapped as its own package is not part of its parent's tree
                if not any(rel.parts[0] == other.split(".")[-1] and other.startswith(name + ".")
                           for other in mapping if other != name):
                    out.add(f"{prefix}/{rel.as_posix()}")
    return out


def _source_copy(dest: Path) -> Path:
    """The checkout's files (tracked and untracked, ignored ones excluded) copied to ``dest``.

    Building from a copy keeps stale ``build/`` folders of the checkout out of the wheel.
    """
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split("\n")
    for f in filter(None, files):
        src = ROOT / f
        if src.is_file():
            (dest / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / f)
    return dest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    src = _source_copy(tmp_path_factory.mktemp("src"))
    _run([sys.executable, "-m", "build", "--wheel", "--outdir", str(out), str(src)], cwd=src)
    wheels = sorted(out.glob("pvbench-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_wheel_holds_every_package_file(wheel: Path):
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = sorted(_expected_files() - names)
    assert not missing, f"files of the checkout missing from the wheel: {missing}"
    assert "pvbench/commands/__init__.py" in names
    assert "pvbench/assets/robot/spherical_robot.xml" in names
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    requires = [ln for ln in zipfile.ZipFile(wheel).read(meta).decode().splitlines() if ln.startswith("Requires-Dist")]
    core = [ln for ln in requires if "extra ==" not in ln]
    assert not any("pytest" in ln for ln in core), f"pytest is a core dependency: {core}"


@pytest.fixture(scope="module")
def fresh_venv(wheel: Path, tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("fresh")
    env_dir = base / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    # The installed third-party distributions, pvbench's own install left out.
    deps = base / "deps"
    deps.mkdir()
    site = Path(sysconfig.get_paths()["purelib"])
    for entry in site.iterdir():
        name = entry.name.lower()
        if name.startswith(("pvbench", "__editable__", "_pvbench", "__pycache__")) or name.endswith(".pth"):
            continue
        (deps / entry.name).symlink_to(entry)
    fresh_site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=base).stdout.strip())
    (fresh_site / "_pvbench_test_deps.pth").write_text(str(deps) + "\n")
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    env.pop("PYTHONPATH", None)
    _run([str(py), "-m", "pip", "install", "-q", str(wheel)], cwd=base, env=env)
    return env_dir


def _pvbench(env_dir: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PVBENCH_WORKSPACE")}
    env["PVBENCH_WORKSPACE"] = str(cwd / "ws")
    return _run([str(env_dir / "bin" / "pvbench"), *args], cwd=cwd, env=env)


def test_installed_wheel_runs_outside_the_checkout(fresh_venv: Path, tmp_path: Path):
    where = _run([str(fresh_venv / "bin" / "python"), "-c", "import pvbench; print(pvbench.__file__)"], cwd=tmp_path).stdout
    assert str(fresh_venv) in where and str(ROOT) not in where, where

    models = _pvbench(fresh_venv, tmp_path, "models")
    assert "duck" in models.stdout and "eggbox" in models.stdout

    out = tmp_path / "ds"
    _pvbench(fresh_venv, tmp_path, "render", "--objects", "duck", "--occlusion", "0.3", "--count", "2",
             "--split", "test", "--size", "320x240", "--out", str(out))
    assert len(list((out / "test" / "000000" / "rgb").glob("*.png"))) == 2

    check = _pvbench(fresh_venv, tmp_path, "check", str(out))
    assert "OK: 0 errors" in check.stdout, check.stdout

    helptext = _pvbench(fresh_venv, tmp_path, "train", "--help")
    assert "--variant" in helptext.stdout
