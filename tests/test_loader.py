"""cartan.load_frame: one loader for files, module names, module objects and specs."""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import pytest

import cartan
import fake_frame
from cartan import contract, loader
from conftest import ROOT


def test_contract_names_match_the_fake_frame():
    # the hand-written frame holds exactly the contract's names: the tests below drop from it
    assert set(fake_frame.CONSTANTS) | set(fake_frame.FUNCTIONS) == \
        set(contract.NAMES + contract.IDENTITY + contract.FUNCTIONS)


def test_loads_a_file_and_the_module_works(tmp_path):
    import torch

    mod = cartan.load_frame(fake_frame.write(tmp_path))
    assert isinstance(mod, cartan.Frame) and mod.STATE_NAMES == ("p", "v")
    x = torch.tensor([[2.0, 3.0]])
    torch.testing.assert_close(mod.phi(mod.gamma(x), x), torch.tensor([[0.0, 3.0]]))
    assert cartan.load_frame(str(tmp_path / "line_torch.py")) is mod  # unchanged: same module
    (tmp_path / "copy").mkdir()
    copy = fake_frame.write(tmp_path / "copy")
    assert cartan.load_frame(copy) is not mod and cartan.load_frame(copy).__file__ == str(copy)
    assert cartan.load_frame(mod) is mod


def test_same_stem_different_content_are_different_modules(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    one = cartan.load_frame(fake_frame.write(tmp_path / "a", sha="1" * 64))
    two = cartan.load_frame(fake_frame.write(tmp_path / "b", sha="2" * 64))
    assert one is not two and (one.SPEC_SHA256, two.SPEC_SHA256) == ("1" * 64, "2" * 64)
    assert one.__name__ in sys.modules and two.__name__ in sys.modules


def test_importable_module_name(tmp_path, monkeypatch):
    pkg = tmp_path / "mypkg_frames_test"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    fake_frame.write(pkg)
    monkeypatch.syspath_prepend(str(tmp_path))
    mod = cartan.load_frame("mypkg_frames_test.line_torch")
    assert mod.__name__ == "mypkg_frames_test.line_torch" and mod.REDUCED_NAMES == ("v",)


@pytest.mark.parametrize("drop", [
    ("SPEC", "SPEC_SHA256", "BACKEND", "sample_group"),  # a module from before the contract
    ("PARAM_KINDS",),
    ("reconstruct", "reduce_delta"),
    ("STATE_NAMES", "gamma"),
], ids=lambda d: "-".join(d))
def test_incomplete_module_is_refused_naming_what_it_lacks(tmp_path, drop):
    path = fake_frame.write(tmp_path, drop=drop)
    with pytest.raises(cartan.CartanError) as err:
        cartan.load_frame(path)
    msg = str(err.value)
    assert str(path) in msg and "is not a cartan frame module" in msg
    assert msg.endswith("lacks " + ", ".join(n for n in contract.NAMES + contract.IDENTITY +
                                             contract.FUNCTIONS if n in drop))
    module = types.ModuleType("handmade")
    with pytest.raises(cartan.CartanError, match="handmade is not a cartan frame module"):
        cartan.load_frame(module)


@pytest.mark.parametrize("case", ["missing-file", "missing-py", "not-importable", "backend",
                                  "unknown-backend", "missing-spec"])
def test_bad_references(tmp_path, case):
    numpy_frame = fake_frame.write(tmp_path, "line_numpy", backend="numpy")
    arg, kwargs, fragments = {
        "missing-file": (str(tmp_path / "nope" / "x_torch"), {}, ["frame file", "does not exist"]),
        "missing-py": ("line_torch.py", {}, ["frame file line_torch.py does not exist"]),
        "not-importable": ("no_such_pkg.car_torch", {}, ["cannot import frame module",
                                                        "no_such_pkg", "pass a generated file"]),
        "backend": (numpy_frame, {}, ["numpy frame of specs/line.yaml", "backend='numpy'"]),
        "unknown-backend": (numpy_frame, {"backend": "jax"}, ["unknown backend 'jax'"]),
        "missing-spec": (str(tmp_path / "none.yaml"), {}, ["none.yaml", "file not found"]),
    }[case]
    with pytest.raises(cartan.CartanError) as err:
        cartan.load_frame(arg, **kwargs)
    for fragment in fragments:
        assert fragment in str(err.value)
    assert cartan.load_frame(numpy_frame, backend="numpy").BACKEND == "numpy"


# --- specs: derived into the cache ------------------------------------------------------------

def test_spec_is_derived_once_into_a_content_keyed_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    (tmp_path / "pyproject.toml").write_text("")  # a user's project holding specs/car.yaml
    (tmp_path / "specs").mkdir()
    spec = tmp_path / "specs" / "car.yaml"
    spec.write_text((ROOT / "specs" / "car.yaml").read_text())
    target = loader._derived(spec, "torch")
    assert target.parent.parent == tmp_path / "cache" / cartan.__version__
    assert target.name == "car_torch.py"
    assert target.with_name("car_numpy.py").is_file()
    # the committed module, byte for byte (its spec has the same name in its project)
    assert target.read_bytes() == (ROOT / "generated" / "car_torch.py").read_bytes()
    assert cartan.load_frame(spec).__file__ == str(target)
    # found again without deriving
    monkeypatch.setattr(cartan.api, "derive", lambda *a: pytest.fail("derived twice"))
    assert loader._derived(spec, "torch") == target
    # a change to the spec's content is a new entry
    spec.write_text(spec.read_text().replace("name: car", "name: car2", 1))
    with pytest.raises(pytest.fail.Exception, match="derived twice"):
        loader._derived(spec, "torch")


def test_bad_spec_is_a_spec_error_and_leaves_no_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("state: [y, z\n")
    with pytest.raises(cartan.SpecError, match="bad.yaml"):
        cartan.load_frame(bad)
    assert not (tmp_path / "cache").exists()


def test_unwritable_cache_is_a_clear_error(tmp_path, monkeypatch):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    monkeypatch.setenv("CARTAN_CACHE", str(blocker))
    with pytest.raises(cartan.CartanError, match="cannot write the derived frame of .*point_mass"
                                                 ".*set CARTAN_CACHE to a writable folder"):
        cartan.load_frame(ROOT / "specs" / "point_mass.yaml")


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("CARTAN_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert loader.cache_dir() == tmp_path / "xdg" / "cartan"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert loader.cache_dir() == tmp_path / "home" / ".cache" / "cartan"
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "mine"))
    assert loader.cache_dir() == tmp_path / "mine"


def test_import_cartan_does_not_import_torch():
    code = "import sys, cartan; cartan.load_frame; cartan.Frame; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(ROOT), check=True)
    assert out.stdout.strip() == "False"
