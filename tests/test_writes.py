"""Writing output: all or nothing, only regular files, one module stem per spec, output folders
as packages, and a clean end under SIGINT / SIGTERM (cartan.files)."""

from __future__ import annotations

import importlib
import importlib.util
import keyword
import os
import signal
import stat
import subprocess
import sys
import textwrap
import unicodedata
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cli
from cartan import CartanError, files
from cartan.harness import data
from conftest import WAIT_S, default_sigint

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "specs" / "point_mass.yaml"  # quick to derive
MODULES = ["point_mass_numpy.py", "point_mass_torch.py"]


def _tree(folder: Path) -> dict[str, str]:
    """Every entry under folder (relative name -> kind or content), links not followed."""
    out = {}
    for p in sorted(folder.rglob("*")):
        st = os.lstat(p)
        out[str(p.relative_to(folder))] = p.read_text() if stat.S_ISREG(st.st_mode) else stat.filemode(st.st_mode)[0]
    return out


def _no_temporaries(folder: Path) -> None:
    assert not [p for p in folder.rglob(".*.tmp")], "temporary files left behind"


def _derive(capsys, *argv) -> tuple[int, str]:
    code = cli.main(["derive", "-q", *map(str, argv)])
    return code, capsys.readouterr().err


# --------------------------------------------------------------------- refused output paths
def _link_dev_null(out, tmp):
    os.symlink("/dev/null", out / "point_mass_numpy.py")


def _fifo(out, tmp):
    os.mkfifo(out / "point_mass_torch.py")


def _folder(out, tmp):
    (out / "point_mass_numpy.py").mkdir()


def _dangling(out, tmp):
    os.symlink(tmp / "nowhere.py", out / "point_mass_torch.py")


def _link_to_folder(out, tmp):
    (tmp / "elsewhere").mkdir()
    os.symlink(tmp / "elsewhere", out / "point_mass_numpy.py")


def _report_dev_null(out, tmp):
    (tmp / "rep").mkdir()
    os.symlink("/dev/null", tmp / "rep" / "point_mass.md")


# (id, obstacle made in out/, -o relative to tmp, --report folder or None, fragments in stderr)
TARGETS = [
    ("module-links-to-dev-null", _link_dev_null, "out", None, ["point_mass_numpy.py", "a character device (through a symbolic link)"]),
    ("module-is-fifo", _fifo, "out", None, ["point_mass_torch.py", "a FIFO"]),
    ("module-is-folder", _folder, "out", None, ["point_mass_numpy.py", "it is a folder"]),
    ("module-is-dangling-link", _dangling, "out", None, ["point_mass_torch.py", "dangling symbolic link"]),
    ("module-links-to-folder", _link_to_folder, "out", None, ["point_mass_numpy.py", "a folder (through a symbolic link)"]),
    ("out-is-dev-null", None, "/dev/null", None, ["cannot write into /dev/null: /dev/null is not a folder"]),
    ("out-is-a-file", None, "out/sentinel.txt", None, ["sentinel.txt is not a folder"]),
    ("out-under-a-file", None, "out/sentinel.txt/sub", None, ["sentinel.txt is not a folder"]),
    ("report-links-to-dev-null", _report_dev_null, "out", "rep", ["point_mass.md", "a character device"]),
    ("report-under-a-file", None, "out", "out/sentinel.txt/rep", ["sentinel.txt is not a folder"]),
]


@pytest.mark.parametrize("make,out,report,fragments", [c[1:] for c in TARGETS], ids=[c[0] for c in TARGETS])
def test_bad_output_path_is_refused_and_nothing_written(tmp_path, capsys, make, out, report, fragments):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "sentinel.txt").write_text("keep\n")
    if make:
        make(tmp_path / "out", tmp_path)
    before = _tree(tmp_path)
    argv = [SPEC, "-o", tmp_path / out] + (["--report", tmp_path / report] if report else [])
    code, err = _derive(capsys, *argv)
    assert code == 2
    for fragment in fragments:
        assert fragment in err, f"expected {fragment!r} in:\n{err}"
    assert "Traceback" not in err and err.count("\n") == 1
    assert _tree(tmp_path) == before
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_a_bad_output_folder_is_refused_before_solving(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("state: [x\n")  # invalid: solving first would report this
    for argv in (["-o", "/dev/null"], ["-o", tmp_path, "--report", bad / "rep"]):
        code, err = _derive(capsys, bad, *argv)
        assert code == 2 and "is not a folder" in err and "invalid YAML" not in err


@pytest.mark.parametrize("out,fragment", [
    ("/proc/cartan-not-a-process/frames", "cannot create the folder /proc/cartan-not-a-process"),
    ("/sys/kernel", "/sys/kernel"),  # exists; sysfs refuses new files even to root
], ids=["not-creatable", "not-writable"])
def test_unwritable_output_folder_is_a_clear_error(capsys, out, fragment):
    if not os.path.isdir("/" + out.split("/")[1]):
        pytest.skip(f"no {out.split('/')[1]} file system here")
    code, err = _derive(capsys, SPEC, "-o", out)
    assert code == 2 and fragment in err and "Traceback" not in err
    assert not any(os.path.lexists(Path(out) / m) for m in MODULES)


def test_report_failure_rolls_back_the_modules_and_created_folders(tmp_path, capsys):
    """The report folder passes the early checks (it exists) but refuses the write itself
    (sysfs, even for root), after the modules were staged: neither modules nor folders stay."""
    if not os.path.isdir("/sys/kernel"):
        pytest.skip("no /sys/kernel here")
    out = tmp_path / "new" / "deep"
    code, err = _derive(capsys, SPEC, "-o", out, "--report", "/sys/kernel")
    assert code == 2 and "point_mass.md" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_a_good_derive_replaces_old_files_and_leaves_no_temporaries(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "point_mass_numpy.py").write_text("# old\n")
    real = tmp_path / "real.py"
    real.write_text("# old\n")
    os.symlink(real, out / "point_mass_torch.py")  # a link to a regular file: the file is replaced
    code, _ = _derive(capsys, SPEC, "-o", out, "--report", tmp_path / "rep")
    assert code == 0
    assert (out / "point_mass_numpy.py").read_bytes() == (ROOT / "generated" / "point_mass_numpy.py").read_bytes()
    assert os.path.islink(out / "point_mass_torch.py")
    assert real.read_bytes() == (ROOT / "generated" / "point_mass_torch.py").read_bytes()
    assert (tmp_path / "rep" / "point_mass.md").read_text() == (ROOT / "docs" / "specs" / "point_mass.md").read_text()
    _no_temporaries(tmp_path)


# --------------------------------------------------------------------- the transaction itself
def test_staged_failure_removes_temporaries_and_created_folders(tmp_path):
    (tmp_path / "keep.txt").write_text("old\n")

    def fails(fh):
        fh.write(b"partial")
        raise RuntimeError("writer failed")

    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with pytest.raises(RuntimeError, match="writer failed"):
        files.write_all({tmp_path / "keep.txt": "new\n", tmp_path / "a" / "b" / "c.bin": b"x",
                         tmp_path / "a" / "d.npz": fails})
    assert _tree(tmp_path) == {"keep.txt": "old\n"}
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def test_staged_writes_text_bytes_and_writers_with_the_umask_mode(tmp_path):
    paths = files.write_all({tmp_path / "t.txt": "é\n", tmp_path / "b.bin": b"\0\1", tmp_path / "s" / "w": lambda f: f.write(b"w")})
    assert paths == [tmp_path / "t.txt", tmp_path / "b.bin", tmp_path / "s" / "w"]
    assert (tmp_path / "t.txt").read_bytes() == "é\n".encode() and (tmp_path / "b.bin").read_bytes() == b"\0\1"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(tmp_path / "t.txt").st_mode) == 0o666 & ~umask


def test_the_same_target_twice_is_refused(tmp_path):
    (tmp_path / "sub").mkdir()
    with pytest.raises(CartanError, match="written twice"):
        with files.Staged() as st:
            st.add(tmp_path / "x.py", "a")
            st.add(tmp_path / "sub" / ".." / "x.py", "b")
    assert list(tmp_path.iterdir()) == [tmp_path / "sub"]


# --------------------------------------------------------------------- module stems
def _copy_spec(folder: Path, name: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(SPEC.read_text())
    return path


def test_two_specs_with_one_stem_are_refused_before_solving(tmp_path, capsys):
    a = _copy_spec(tmp_path / "dir1", "point_mass.yaml")
    b = tmp_path / "dir2" / "point_mass.yaml"
    b.parent.mkdir()
    b.write_text("state: [x\n")  # invalid: a refusal after parsing would report this instead
    code, err = _derive(capsys, a, b, "-o", tmp_path / "out")
    assert code == 2 and f"{a} and {b} would write the same files point_mass_*" in err
    assert "invalid YAML" not in err and not (tmp_path / "out").exists()


def test_stems_that_become_equal_are_refused(tmp_path, capsys):
    a, b = _copy_spec(tmp_path, "my-frame.yaml"), _copy_spec(tmp_path, "my_frame.yaml")
    code, err = _derive(capsys, a, b, "-o", tmp_path / "out")
    assert code == 2 and f"{a} and {b} would write the same files my_frame_*" in err
    assert not (tmp_path / "out").exists()


def _import(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("file_stem,stem", [
    ("my-frame", "my_frame"), ("2d", "_2d"), ("point mass", "point_mass"), ("véhicule", "vehicule"),
    ("class", "class"), ("ﬁle", "file"),
], ids=["dash", "leading-digit", "space", "accent", "keyword-kept", "ligature"])
def test_non_identifier_stems_become_module_names_with_the_same_numbers(tmp_path, capsys, monkeypatch, file_stem, stem):
    spec = _copy_spec(tmp_path, f"{file_stem}.yaml")
    out = tmp_path / "out"
    code, err = _derive(capsys, spec, "-o", out, "--backend", "numpy")
    assert code == 0
    assert (f"writing {stem}_*.py" in err) == (file_stem != stem)
    assert sorted(p.name for p in out.iterdir()) == sorted(["__init__.py", f"{stem}_numpy.py"])
    monkeypatch.syspath_prepend(str(out))
    mine = importlib.import_module(f"{stem}_numpy")  # importable by its name
    golden = _import(ROOT / "generated" / "point_mass_numpy.py")
    rng = np.random.default_rng(0)
    x, g = rng.normal(size=(50, 4)), rng.normal(size=(50, 2))
    for name, args in [("gamma", (x,)), ("rho", (x,)), ("phi", (g, x))]:
        np.testing.assert_array_equal(getattr(mine, name)(*args), getattr(golden, name)(*args))
    sys.modules.pop(f"{stem}_numpy")


def test_a_stem_with_nothing_to_keep_is_refused(tmp_path, capsys):
    spec = _copy_spec(tmp_path, "車.yaml")
    code, err = _derive(capsys, spec, "-o", tmp_path / "out")
    assert code == 2 and "cannot make a Python module name" in err and "'車'" in err
    assert not (tmp_path / "out").exists()


def test_module_stem_keeps_identifiers():
    for stem in ("car", "reacher_v5", "_x", "None", "class"):
        assert files.module_stem(stem) == stem


@settings(max_examples=300, deadline=None)
@given(st.text(min_size=1, max_size=30))
def test_module_stem_of_any_name_is_importable_or_refused(name):
    try:
        stem = files.module_stem(name)
    except CartanError as exc:
        assert "cannot make a Python module name" in str(exc)
        assert not any(c.isascii() and c.isalnum() for c in unicodedata.normalize("NFKD", name))
        return
    for backend in ("numpy", "torch"):
        module = f"{stem}_{backend}"
        assert module.isascii() and module.isidentifier() and not keyword.iskeyword(module)
    assert files.module_stem(stem) == stem  # a module name is kept as it is


# --------------------------------------------------------------------- output as a package
def test_output_folder_is_an_importable_package(tmp_path, capsys):
    frames = tmp_path / "mypkg" / "frames"
    code, _ = _derive(capsys, ROOT / "specs" / "car.yaml", "-o", frames)
    assert code == 0
    assert (frames / "__init__.py").read_bytes() == (ROOT / "generated" / "__init__.py").read_bytes()
    script = textwrap.dedent("""
        import numpy as np, torch
        from mypkg.frames import car_torch
        x = torch.tensor([[1.0, 2.0, 0.3, -0.2, 0.6, 0.8], [-3.0, 0.5, 1.0, 1.0, -1.0, 0.0]], dtype=torch.float64)
        print(repr(car_torch.gamma(x).numpy().tolist()))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": ""})
    assert proc.returncode == 0, proc.stderr
    got = np.array(eval(proc.stdout))
    # Hand-derived (state y, z, v_y, v_z, h_y, h_z): the frame turns the heading onto (1, 0) and
    # moves the position to 0:
    # theta = -atan2(h_z, h_y), (ty, tz) = -R(theta) (y, z).
    x = np.array([[1.0, 2.0, 0.3, -0.2, 0.6, 0.8], [-3.0, 0.5, 1.0, 1.0, -1.0, 0.0]])
    theta = -np.arctan2(x[:, 5], x[:, 4])
    c, s = np.cos(theta), np.sin(theta)
    expected = np.stack([-(c * x[:, 0] - s * x[:, 1]), -(s * x[:, 0] + c * x[:, 1]), theta], axis=1)
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_a_users_init_is_left_alone_and_ours_is_the_same_for_any_specs(tmp_path, capsys):
    one, both = tmp_path / "one", tmp_path / "both"
    assert _derive(capsys, SPEC, "-o", one)[0] == 0
    assert _derive(capsys, SPEC, ROOT / "specs" / "goal.yaml", "-o", both)[0] == 0
    assert (one / "__init__.py").read_bytes() == (both / "__init__.py").read_bytes()
    (one / "__init__.py").write_text("from .point_mass_numpy import gamma  # mine\n")
    assert _derive(capsys, SPEC, "-o", one)[0] == 0
    assert (one / "__init__.py").read_text() == "from .point_mass_numpy import gamma  # mine\n"


# --------------------------------------------------------------------- signals
# The child derives point_mass with files._write_temp wrapped: after the temporary file number
# `pause_after` is written it reports "staged" and sleeps, so the parent signals it mid-write.
# With `kill_in_rename`, it instead sends itself SIGTERM from inside the first rename.
CHILD = """
import os, signal, sys, time
import cli
from cartan import files

pause_after, kill_in_rename = int(sys.argv[1]), sys.argv[2] == "1"
write_temp, replace, written = files._write_temp, os.replace, []

def slow_write_temp(*args):
    write_temp(*args)
    written.append(1)
    if len(written) == pause_after:
        print("staged", flush=True)
        time.sleep(600)

def replace_then_term(src, dst):
    replace(src, dst)
    os.kill(os.getpid(), signal.SIGTERM)

files._write_temp = slow_write_temp
if kill_in_rename:
    files.os.replace = replace_then_term
sys.exit(cli.main(["derive", "-q", sys.argv[3], "-o", sys.argv[4], "--report", sys.argv[5]]))
"""


def _child(tmp_path, pause_after, kill_in_rename=False):
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(pause_after), "1" if kill_in_rename else "0", str(SPEC),
         str(tmp_path / "out" / "frames"), str(tmp_path / "rep")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=default_sigint)


@pytest.mark.parametrize("signum,status,message", [
    (signal.SIGTERM, 143, "cartan: terminated"), (signal.SIGINT, 130, "cartan: interrupted"),
], ids=["SIGTERM", "SIGINT"])
def test_signal_while_writing_leaves_nothing(tmp_path, signum, status, message):
    child = _child(tmp_path, pause_after=2)
    assert child.stdout.readline() == "staged\n"
    assert list((tmp_path / "out" / "frames").glob(".*.tmp")), "the child should be mid-write"
    child.send_signal(signum)
    out, err = child.communicate(timeout=WAIT_S)
    assert child.returncode == status
    assert err.strip() == message  # one line, no traceback
    assert list(tmp_path.iterdir()) == []  # no modules, no reports, no temporaries, no folders


def test_sigterm_during_the_renames_waits_until_every_file_is_in_place(tmp_path):
    child = _child(tmp_path, pause_after=0, kill_in_rename=True)
    out, err = child.communicate(timeout=WAIT_S)
    assert child.returncode == 143 and err.strip() == "cartan: terminated"
    assert sorted(p.name for p in (tmp_path / "out" / "frames").iterdir()) == ["__init__.py", *MODULES]
    assert [p.name for p in (tmp_path / "rep").iterdir()] == ["point_mass.md"]
    _no_temporaries(tmp_path)


# --------------------------------------------------------------------- collect -o
@pytest.mark.parametrize("make,fragment", [
    (lambda tmp: Path("/dev/null"), "a character device"),
    (lambda tmp: (os.mkfifo(tmp / "pipe.npz"), tmp / "pipe.npz")[1], "a FIFO"),
    (lambda tmp: (os.symlink(tmp / "nowhere", tmp / "l.npz"), tmp / "l.npz")[1], "dangling"),
    (lambda tmp: tmp, "a folder"),
    (lambda tmp: ((tmp / "f").write_text(""), tmp / "f" / "d.npz")[1], "is not a folder"),
], ids=["dev-null", "fifo", "dangling-link", "folder", "under-a-file"])
def test_collect_refuses_a_bad_output_before_collecting(tmp_path, make, fragment):
    target = make(tmp_path)
    before = _tree(tmp_path)
    with pytest.raises(CartanError, match=fragment):
        # a count that would take hours: the refusal must come before any episode runs
        data.collect("reacher", 10**9, "random", 0, target, progress=False)
    assert _tree(tmp_path) == before
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_collect_command_exit_status_for_dev_null(capsys):
    code = cli.main(["collect", "reacher", "--transitions", "1000000000", "--policy", "random", "-q", "-o", "/dev/null"])
    err = capsys.readouterr().err
    assert code == 2 and "/dev/null" in err and "character device" in err and "Traceback" not in err
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
