"""Nothing cartan reads that it did not just write runs as code (issue 21, item 1).

A frame named in a file (a results folder's summary.json) is loaded only from a spec or from a
module that is byte for byte what cartan regenerates from the spec its header names; the derive
cache is keyed by cartan's own code and sympy's version and verified before anything in it runs.
Every hostile input here would, if executed, create the file PAYLOAD_RAN: the tests check both
the refusal (one line, naming the file) and that the payload did not run.
"""

from __future__ import annotations

import json
import os
import shutil
import sys

import pytest

import cartan
from cartan import cli, loader
from conftest import ROOT

STEM = "point_mass"  # the cheapest shipped spec to derive (0.1 s): these tests derive it often
SPEC = ROOT / "specs" / f"{STEM}.yaml"
GENERATED = (ROOT / "generated" / f"{STEM}_torch.py").read_text()
PAYLOAD = "import pathlib; pathlib.Path({marker!r}).write_text('ran')\n"


@pytest.fixture
def place(tmp_path, monkeypatch):
    """Work in tmp_path with a cache of its own; returns (folder, marker path)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CARTAN_CACHE", str(tmp_path / "cache"))
    return tmp_path, tmp_path / "PAYLOAD_RAN"


def _payload(marker) -> str:
    return PAYLOAD.format(marker=str(marker))


def _header_lines() -> str:
    return "".join(line + "\n" for line in GENERATED.splitlines()
                   if line.startswith(("SPEC =", "SPEC_SHA256 =", "BACKEND =")))


def _other_sha(text: str) -> str:
    """The text with the first hex digit of its SPEC_SHA256 changed."""
    head, _, rest = text.partition('SPEC_SHA256 = "')
    return head + 'SPEC_SHA256 = "' + ("0" if rest[0] != "0" else "1") + rest[1:]


# name -> (file name, text given the marker): every one would run the payload if imported
HOSTILE = {
    "plain-python": ("payload.py", lambda m: _payload(m)),
    "generated-plus-a-line": (f"{STEM}_torch.py", lambda m: GENERATED + _payload(m)),
    "payload-before-generated": (f"{STEM}_torch.py", lambda m: _payload(m) + GENERATED),
    "generated-with-a-line-changed": (f"{STEM}_torch.py", lambda m: GENERATED.replace(
        "\nimport torch\n", "\nimport torch\n" + _payload(m), 1)),
    "header-lines-only": (f"{STEM}_torch.py", lambda m: _header_lines() + _payload(m)),
    "header-naming-an-absolute-spec": (f"{STEM}_torch.py", lambda m: _header_lines().replace(
        '"specs/point_mass.yaml"', '"' + str(SPEC) + '"') + _payload(m)),
    "header-naming-a-parent-spec": (f"{STEM}_torch.py", lambda m: _header_lines().replace(
        '"specs/point_mass.yaml"', '"../specs/point_mass.yaml"') + _payload(m)),
    "header-with-another-sha": (f"{STEM}_torch.py", lambda m: _other_sha(GENERATED) + _payload(m)),
    "not-utf8": (f"{STEM}_torch.py", lambda m: _payload(m) + "# \udcff\n"),
    "other-suffix": ("payload.txt", lambda m: _payload(m)),
    "compiled-suffix": ("payload.pyc", lambda m: _payload(m)),
    "no-suffix": ("payload", lambda m: _payload(m)),
}


def _write(folder, name, text):
    path = folder / "results" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text.encode("utf-8", "surrogateescape"))
    return path


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_frame_named_in_a_file_is_never_imported_unless_cartan_regenerates_it(place, case):
    folder, marker = place
    name, text = HOSTILE[case]
    path = _write(folder, name, text(marker))
    with pytest.raises(cartan.CartanError) as err:
        cartan.load_frame(f"results/{name}", named_in="results/summary.json")
    msg = str(err.value)
    assert not marker.exists(), "the payload ran"
    assert "\n" not in msg and msg.startswith("error: results/summary.json names the frame")
    assert name in msg
    assert path.is_file()


def test_a_module_name_in_a_file_is_never_imported(place, monkeypatch):
    folder, marker = place
    (folder / "payload_module_21.py").write_text(_payload(marker))
    monkeypatch.syspath_prepend(str(folder))
    with pytest.raises(cartan.CartanError, match="cartan imports no module named in a file"):
        cartan.load_frame("payload_module_21", named_in="summary.json")
    assert not marker.exists() and "payload_module_21" not in sys.modules


def test_a_spec_named_in_a_file_is_data(place):
    """A "spec" holding Python is parsed as YAML and refused as a spec; nothing in it runs."""
    folder, marker = place
    _write(folder, "payload.yaml", _payload(marker))
    with pytest.raises(cartan.SpecError):
        cartan.load_frame("results/payload.yaml", named_in="results/summary.json")
    assert not marker.exists()


def test_generated_modules_and_specs_named_in_a_file_load(place):
    folder, _ = place
    # the checkout's own file (a relative reference found through the checkout in the harness)
    a = cartan.load_frame(ROOT / "generated" / f"{STEM}_torch.py", named_in="summary.json")
    # a byte-identical copy elsewhere: its spec is found in cartan's checkout
    copy = _write(folder, f"{STEM}_torch.py", GENERATED)
    b = cartan.load_frame(copy, named_in="summary.json")
    c = cartan.load_frame(SPEC, named_in="summary.json")
    for m in (a, b, c):
        assert m.SPEC == f"specs/{STEM}.yaml" and m.BACKEND == "torch"
    assert b.__file__ == str(copy)
    # the numpy module, asked for as such
    assert cartan.load_frame(ROOT / "generated" / f"{STEM}_numpy.py", "numpy", named_in="x").BACKEND == "numpy"
    with pytest.raises(cartan.CartanError, match=f"the numpy frame of specs/{STEM}.yaml, not the torch one"):
        cartan.load_frame(ROOT / "generated" / f"{STEM}_numpy.py", named_in="x")


def test_a_stale_generated_module_is_refused_with_what_to_do(place):
    """Generated by another cartan (a header changed): refused, naming the spec to rederive."""
    folder, _ = place
    stale = GENERATED.replace(f"# Generated by cartan {cartan.__version__}", "# Generated by cartan 0.0.9", 1)
    assert stale != GENERATED
    _write(folder, f"{STEM}_torch.py", stale)
    with pytest.raises(cartan.CartanError, match=rf"differs from the module this cartan generates from "
                                                 rf".*{STEM}.yaml .*regenerate it with `cartan derive specs/{STEM}.yaml`"):
        cartan.load_frame(f"results/{STEM}_torch.py", named_in="results/summary.json")


# --- cartan plan: the reproduction of issue 21 -----------------------------------------------

def _results_folder(folder, frame_ref):
    """A results folder as a colleague might hand it over: summary.json naming ``frame_ref`` as
    the symmetric arm's frame, and an (empty) model file the summary lists."""
    models = folder / "results" / "models"
    models.mkdir(parents=True, exist_ok=True)
    (models / "symmetric_d1_s0.pt").write_bytes(b"")
    summary = {"config": {"env": "parking", "arms": ["symmetric"], "seeds": 1, "depths": [1],
                          "fractions": [], "efficiency_depths": [1],
                          "frames": {"symmetric": frame_ref}},
               "arms": {"symmetric": {"model": "equivariant", "frame": frame_ref}},
               "runs": [{"model": "models/symmetric_d1_s0.pt"}]}
    (folder / "results" / "summary.json").write_text(json.dumps(summary))


@pytest.mark.parametrize("case", ["plain-python", "generated-plus-a-line", "header-lines-only"])
def test_plan_does_not_run_code_from_a_results_folder(place, capsys, case):
    folder, marker = place
    name, text = HOSTILE[case]
    _write(folder, name, text(marker))
    _results_folder(folder, f"results/{name}")
    code = cli.main(["plan", "parking", "--models", "results", "--arms", "symmetric", "--seeds", "1",
                     "--fractions", "100%", "--episodes", "1", "--max-steps", "1", "-q",
                     "--out", "out"])
    err = capsys.readouterr().err
    assert not marker.exists(), "the payload ran"
    assert code == 2, err
    assert err.count("\n") == 1 and "results/summary.json names the frame" in err and name in err
    assert not (folder / "out").exists()


# --- the derive cache -------------------------------------------------------------------------

@pytest.fixture
def cached_spec(place):
    folder, marker = place
    module = cartan.load_frame(SPEC)
    target = loader._derived(SPEC, "torch")
    assert module.__file__ == str(target) and (target.parent / loader.MANIFEST).is_file()
    return target, marker


def _truncate(target, marker):
    target.write_bytes(target.read_bytes()[: len(target.read_bytes()) // 2])


def _append(target, marker):
    target.write_text(target.read_text() + _payload(marker))


def _prepend(target, marker):
    target.write_text(_payload(marker) + target.read_text())


def _symlink(target, marker):
    evil = target.parent.parent / "evil.py"
    evil.write_text(_payload(marker) + GENERATED)
    target.unlink()
    os.symlink(evil, target)


def _no_manifest(target, marker):
    _append(target, marker)
    (target.parent / loader.MANIFEST).unlink()


def _garbage_manifest(target, marker):
    _append(target, marker)
    (target.parent / loader.MANIFEST).write_text("[" * 100_000)


def _manifest_of_other_file(target, marker):
    _append(target, marker)
    m = json.loads((target.parent / loader.MANIFEST).read_text())
    m["files"] = {"other.py": m["files"][target.name]}
    (target.parent / loader.MANIFEST).write_text(json.dumps(m))


def _deleted(target, marker):
    target.unlink()


@pytest.mark.parametrize("damage", [_truncate, _append, _prepend, _symlink, _no_manifest,
                                    _garbage_manifest, _manifest_of_other_file, _deleted],
                         ids=lambda f: f.__name__.strip("_"))
def test_a_damaged_cache_entry_is_derived_again_never_imported(cached_spec, damage, monkeypatch):
    target, marker = cached_spec
    damage(target, marker)
    derived = []
    real = cartan.api.derive
    monkeypatch.setattr(cartan.api, "derive", lambda *a, **k: derived.append(a) or real(*a, **k))
    module = cartan.load_frame(SPEC)
    assert not marker.exists(), "a damaged cache entry was imported"
    assert len(derived) == 1
    assert not target.is_symlink() and target.read_bytes() == GENERATED.encode()
    assert module.SPEC == f"specs/{STEM}.yaml" and module.__file__ == str(target)
    # the rewritten entry is trusted again: no third derivation
    cartan.load_frame(SPEC)
    assert len(derived) == 1


def test_cache_key_includes_cartans_code_and_sympys_version(place, monkeypatch):
    """A codegen fix (another digest of cartan's code) or another sympy gives another entry, so
    an old module is never served; the same code and sympy find the entry again."""
    import sympy

    spec = ROOT / "specs" / "point_mass.yaml"
    first = loader._derived(spec, "torch")
    assert loader._derived(spec, "torch") == first
    monkeypatch.setattr(loader, "code_digest", lambda root=None: "0" * 64)
    second = loader._derived(spec, "torch")
    monkeypatch.setattr(sympy, "__version__", sympy.__version__ + ".post1")
    third = loader._derived(spec, "torch")
    assert len({first.parent, second.parent, third.parent}) == 3
    assert first.parent.parent == second.parent.parent == third.parent.parent  # same version folder
    manifest = json.loads((first.parent / loader.MANIFEST).read_text())
    assert manifest["spec"] == "specs/point_mass.yaml"


def test_code_digest_covers_every_python_file_and_template(tmp_path):
    package = ROOT / "cartan"
    copy = tmp_path / "cartan"
    shutil.copytree(package, copy, symlinks=False, ignore=shutil.ignore_patterns("__pycache__"))
    base = loader.code_digest(str(copy))
    assert base == loader.code_digest(str(package))  # content, not location
    (copy / "__pycache__").mkdir(exist_ok=True)
    (copy / "__pycache__" / "codegen.cpython-311.pyc").write_bytes(b"junk")
    (copy / "notes.txt").write_text("not code")
    assert loader.code_digest.__wrapped__(str(copy)) == base
    for edited in ("codegen.py", "templates/module_torch.py.j2", "harness/plan.py"):
        (copy / edited).write_text((package / edited).read_text() + "\n")
        now = loader.code_digest.__wrapped__(str(copy))
        assert now != base, edited
        base = now
