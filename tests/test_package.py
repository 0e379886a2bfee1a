"""The built wheel works on its own: installed into a fresh venv, used from outside the checkout.

The wheel is built (pip, isolated build) from a copy of the source tree, so no stale build/
folder of the checkout can leak into it. To stay near half a minute the fresh venv does not
download cartan's dependencies again: the wheel goes in with --no-deps and a .pth file points
the venv at the running interpreter's site-packages (torch, sympy, ...). `.ci/run` does the full
version: the wheel plus its dependencies from constraints.txt in a second fresh venv.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from cartan import __version__
from conftest import ROOT

IGNORED = shutil.ignore_patterns(".venv", ".git", "build", "dist", "*.egg-info", "__pycache__",
                                 ".pytest_cache", ".hypothesis", "data")


def _run(*cmd, cwd, env=None):
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True)
    assert out.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{out.stdout}\n{out.stderr}"
    return out.stdout


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(ROOT, src, symlinks=True, ignore=IGNORED)
    _run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", tmp / "dist", src, cwd=tmp)
    (whl,) = (tmp / "dist").glob("cartan-*.whl")
    return whl


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("venv")
    env_dir = tmp / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", env_dir, cwd=tmp)
    python = env_dir / "bin" / "python"
    _run(sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", wheel,
         cwd=tmp)
    site = _run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp)
    Path(site.strip(), "_reuse_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return env_dir


def test_wheel_holds_the_package_its_templates_and_no_stray_modules(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"cartan", f"{wheel.name.split('-py')[0]}.dist-info"}, tops  # no top-level cli
    templates = sorted(p.name for p in (ROOT / "templates").glob("*.j2"))
    assert templates and sorted(n.split("/")[-1] for n in names
                                if n.startswith("cartan/templates/")) == templates
    assert "cartan/py.typed" in names
    entry_points = zipfile.ZipFile(wheel).read(
        next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "cartan = cartan.cli:main" in entry_points


def test_installed_wheel_derives_from_any_folder(venv, tmp_path):
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    cartan_bin = venv / "bin" / "cartan"
    assert _run(cartan_bin, "--version", cwd=work, env=env).strip() == f"cartan {__version__}"
    where = _run(venv / "bin" / "python", "-c", "import cartan; print(cartan.__file__)",
                 cwd=work, env=env)
    assert Path(where.strip()).is_relative_to(venv), where  # the wheel's copy, not the checkout
    _run(cartan_bin, "derive", ROOT / "specs" / "car.yaml", "-o", "out", "-q", cwd=work, env=env)
    for name in ("car_numpy.py", "car_torch.py"):
        assert (work / "out" / name).read_bytes() == (ROOT / "generated" / name).read_bytes(), name
