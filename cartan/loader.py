"""One way to get a frame module: :func:`load_frame`.

A frame is a generated module satisfying :class:`cartan.contract.Frame`. ``load_frame`` takes

* a spec (``.yaml``/``.yml``, any case): derived once into a cache folder, then imported from
  there (see "The derive cache" below);
* a generated file (``.py``): imported by file;
* an importable module name (``mypkg.frames.car_torch``);
* a module object (checked and returned).

Files are imported under a name made of their stem and a hash of their location and content,
so two files with the same stem never collide, an unchanged file is imported once and an edited
one afresh. Whatever the source, the module is checked against the contract and a
:class:`~cartan.errors.CartanError` lists the names it lacks.

A frame named in a file (``load_frame(ref, named_in=FILE)``: an experiment's ``summary.json``,
anything cartan reads that it did not just write) is data, never code. Such a reference is
loaded only

* from a spec (derived as above; a spec is parsed as data and nothing in it runs), or
* from a ``.py`` file whose bytes are identical to the module this cartan generates from the spec
  the file's header names (``SPEC``, ``SPEC_SHA256``): the spec is looked up next to the file (in
  each folder above it, the working folder and this checkout), derived (through the cache) and
  rendered in memory, and the file is compared with the rendering before anything is executed;
  then the compared bytes are executed, never the file read again.

Anything else (another ``.py`` file, an edited or stale generated module, a module name, a path
with another suffix) is refused with one line naming ``FILE``, the reference and what is expected.

The derive cache: ``$CARTAN_CACHE``, else ``$XDG_CACHE_HOME/cartan``, else ``~/.cache/cartan``.
An entry is a folder keyed by cartan's version, the spec's content digest (blocks included), its
project-relative name, a digest of cartan's own code (every ``.py`` file and template of the
package: :func:`code_digest`) and sympy's version, so a changed generator or sympy never serves
an old module. Each entry holds a manifest (``MANIFEST.json``) of its files' sha256 digests,
written with the entry; a cached module is read once, checked against the manifest and its bytes
executed. A missing, truncated or edited file (or manifest) makes the entry be derived again and
rewritten; it is never imported. (The manifest detects damage and edits, not someone who can
write your cache folder and rewrites both: such a person can equally edit cartan itself.)
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
import json
import os
import re
import stat
import sys
from pathlib import Path, PurePosixPath
from types import ModuleType

from . import __version__, contract
from .codegen import BACKENDS
from .errors import CartanError
from .files import module_stem

SPEC_SUFFIXES = (".yaml", ".yml")  # compared case-insensitively
MANIFEST = "MANIFEST.json"
CACHE_FORMAT = "cartan-cache/1"
MAX_MODULE_BYTES = 8 * 1024 * 1024  # a generated module (the largest shipped one is 37 KB)
_PACKAGE = Path(__file__).resolve().parent
_CHECKOUT = _PACKAGE.parent  # in a checkout (editable install): the folder of specs/, generated/


def is_spec(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a spec by its suffix (``.yaml``/``.yml``, any case)."""
    return Path(path).suffix.lower() in SPEC_SUFFIXES


def cache_dir() -> Path:
    """Where derived specs are kept (see the module docstring)."""
    if os.environ.get("CARTAN_CACHE"):
        return Path(os.environ["CARTAN_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "cartan"


def load_frame(frame, backend: str = "torch", *, named_in: str | os.PathLike | None = None) -> ModuleType:
    """The frame module for ``frame`` (a spec, a generated file, a module name or a module).

    ``backend`` picks the module derived from a spec, and must match the ``BACKEND`` of a
    module given otherwise. ``named_in``: the file that named ``frame`` (a results folder's
    ``summary.json``, ...): ``frame`` is then data, loaded only from a spec or a generated module
    cartan regenerates byte for byte (see the module docstring). Raises
    :class:`~cartan.errors.CartanError` (a :class:`~cartan.errors.SpecError` for a bad spec) when
    no valid frame module results.
    """
    if backend not in BACKENDS:
        raise CartanError(f"error: unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if named_in is not None:
        module, where = _load_named(frame, backend, named_in), os.fspath(frame)
    elif isinstance(frame, ModuleType):
        module, where = frame, frame.__name__
    else:
        text = os.fspath(frame)
        path = Path(text)
        if is_spec(path):
            module, where = _derived_module(path, backend), text
        elif path.suffix == ".py" or path.exists() or os.sep in text or "/" in text:
            if not path.is_file():
                raise CartanError(f"error: frame file {text} does not exist")
            if path.suffix != ".py":
                raise CartanError(f"error: frame file {text} is neither a spec ({', '.join(SPEC_SUFFIXES)}) "
                                  f"nor a generated module (.py)")
            module, where = _import_file(path), text
        else:
            module, where = _import_name(text), text
    _check(module, where, backend)
    return module


def _check(module: ModuleType, where: str, backend: str) -> None:
    lacking = contract.missing(module)
    if lacking:
        raise CartanError(f"error: {where} is not a cartan frame module (regenerate it with "
                          f"`cartan derive`): it lacks {', '.join(lacking)}")
    if module.BACKEND != backend:
        raise CartanError(f"error: {where} is the {module.BACKEND} frame of {module.SPEC}, "
                          f"not the {backend} one (pass backend={module.BACKEND!r})")


def _import_name(name: str) -> ModuleType:
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        raise CartanError(f"error: cannot import frame module {name!r} ({exc}); pass a "
                          f"generated file (.py) or a spec (.yaml) instead") from None


def _module_name(path: Path, data: bytes) -> str:
    key = hashlib.sha256(str(path.resolve()).encode() + b"\0" + data)
    return f"_cartan_frame_{module_stem(path.stem)}_{key.hexdigest()[:16]}"


def _import_file(path: Path) -> ModuleType:
    name = _module_name(path, path.read_bytes())
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def _exec_bytes(data: bytes, path: Path) -> ModuleType:
    """A module made by executing ``data`` (already verified), as if imported from ``path``."""
    name = _module_name(path, data)
    if name in sys.modules:
        return sys.modules[name]
    module = ModuleType(name)
    module.__file__ = str(path)
    code = compile(data, str(path), "exec", dont_inherit=True)
    sys.modules[name] = module
    try:
        exec(code, module.__dict__)
    except BaseException:
        del sys.modules[name]
        raise
    return module


# --- frames named in files --------------------------------------------------------------------

_IDENTITY = {key: re.compile(rf"^{key} = (.*)$", re.M) for key in ("SPEC", "SPEC_SHA256", "BACKEND")}
_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def _load_named(ref, backend: str, named_in) -> ModuleType:
    named_in = os.fspath(named_in)
    if not isinstance(ref, (str, os.PathLike)):
        raise CartanError(f"error: {named_in}: a frame must be named by a spec (.yaml) or a generated "
                          f"module (.py), got {type(ref).__name__}")
    text = os.fspath(ref)
    path = Path(text)
    head = f"error: {named_in} names the frame {text!r}"
    if is_spec(path):
        return _derived_module(path, backend)
    if path.suffix != ".py":
        raise CartanError(f"{head}, which is neither a spec ({', '.join(SPEC_SUFFIXES)}) nor a generated "
                          f"module (.py); a frame named in a file is loaded only from its spec or from the "
                          f"module cartan generates from it (cartan imports no module named in a file)")
    data = _read_regular(path, MAX_MODULE_BYTES, head)
    return _exec_bytes(_verify_generated(path, data, backend, head), path)


def _read_regular(path: Path, limit: int, head: str) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes, read once (else a CartanError)."""
    try:
        with open(path, "rb") as fh:
            info = os.fstat(fh.fileno())
            if not stat.S_ISREG(info.st_mode):
                raise CartanError(f"{head}, which is not a regular file")
            if info.st_size > limit:
                raise CartanError(f"{head}, a file of {info.st_size} bytes; a generated module has at "
                                  f"most {limit}")
            data = fh.read(limit + 1)
    except FileNotFoundError:
        raise CartanError(f"{head}, which does not exist") from None
    except OSError as exc:
        raise CartanError(f"{head}, which cannot be read ({exc.strerror or exc})") from None
    if len(data) > limit:
        raise CartanError(f"{head}, a file of more than {limit} bytes; a generated module has at most {limit}")
    return data


def _verify_generated(path: Path, data: bytes, backend: str, head: str) -> bytes:
    """``data`` when it is byte for byte the ``backend`` module cartan generates from the spec its
    header names; else a CartanError saying why."""
    expected = ("a module cartan generated from a spec (its SPEC and SPEC_SHA256 lines name the "
                "spec), which it regenerates byte for byte before running it; or name the spec itself")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CartanError(f"{head}, which is not UTF-8 text; expected {expected}") from None
    found = {key: [_literal(v) for v in rx.findall(text)] for key, rx in _IDENTITY.items()}
    if any(len(v) != 1 or not isinstance(v[0], str) for v in found.values()) \
            or not _SHA256.match(found["SPEC_SHA256"][0]):
        raise CartanError(f"{head}, which is not a module cartan generated (no single SPEC, SPEC_SHA256 "
                          f"and BACKEND line); expected {expected}")
    spec_name, sha, module_backend = (found[k][0] for k in ("SPEC", "SPEC_SHA256", "BACKEND"))
    if module_backend != backend:
        raise CartanError(f"{head}, the {module_backend} frame of {spec_name}, not the {backend} one")
    candidates = _spec_candidates(path, spec_name)
    if candidates is None:
        raise CartanError(f"{head}, whose header names the spec {spec_name!r}, not a relative path "
                          f"inside a project; expected {expected}")
    from . import spec as spec_mod
    from .errors import SpecError

    differs = None
    for candidate in candidates:
        try:
            system = spec_mod.load(candidate)
        except SpecError:
            continue
        if system.source != spec_name or system.digest != sha:
            continue  # another spec of that name, or another version of it
        if _derived_source(candidate, backend)[1] == data:
            return data
        differs = candidate
    if differs is not None:
        raise CartanError(f"{head}, which differs from the module this cartan generates from "
                          f"{differs} (edited, or generated by another cartan version); regenerate it "
                          f"with `cartan derive {spec_name}` or name the spec instead")
    raise CartanError(f"{head}, generated from {spec_name} (sha256 {sha[:12]}...), but no spec of that "
                      f"name and content is found next to it (in the folders above it, the working "
                      f"folder or cartan's checkout) to regenerate it from; name the spec instead")


def _literal(text: str):
    """A Python string literal's value (parsed, never executed); None for anything else."""
    import ast

    try:
        value = ast.literal_eval(text.strip())
    except Exception:  # not a literal (or a pathological one): not a generated header line
        return None
    return value if isinstance(value, str) else None


def _spec_candidates(path: Path, spec_name: str) -> list[Path] | None:
    """Existing files that could be the spec ``spec_name`` (a project-relative posix path) of the
    generated module ``path``; None for a name that is not such a path."""
    rel = PurePosixPath(spec_name)
    if not spec_name or rel.is_absolute() or ".." in rel.parts or "\\" in spec_name or not is_spec(rel):
        return None
    folders = list(path.resolve().parents) + [Path.cwd(), _CHECKOUT]
    seen, out = set(), []
    for folder in folders:
        candidate = folder.joinpath(*rel.parts)
        key = str(candidate)
        if key not in seen and candidate.is_file():
            seen.add(key)
            out.append(candidate)
    return out


# --- the derive cache ---------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def code_digest(root: str | None = None) -> str:
    """sha256 over cartan's own code: every ``.py`` file of the package (``root``, default the
    installed package) and its templates, by relative path and content."""
    base = Path(root) if root is not None else _PACKAGE
    files = sorted({p for p in base.rglob("*.py") if "__pycache__" not in p.parts}
                   | set((base / "templates").glob("*.j2")))
    h = hashlib.sha256()
    for p in files:
        h.update(p.relative_to(base).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def _entry_key(system) -> str:
    import sympy

    text = "\n".join([system.digest, system.source, code_digest(), f"sympy {sympy.__version__}"])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _entry(path: Path, backend: str):
    """(spec system, cache folder, module file name) of spec ``path``."""
    from . import spec

    system = spec.load(path)
    folder = cache_dir() / __version__ / _entry_key(system)
    return system, folder, f"{module_stem(system.stem)}_{backend}.py"


def _cached(folder: Path, name: str) -> bytes | None:
    """The bytes of ``folder/name`` when the entry's manifest vouches for them; None otherwise."""
    def read(p: Path, limit: int) -> bytes | None:
        try:
            if not stat.S_ISREG(os.lstat(p).st_mode):  # a link or anything else: not ours
                return None
            with open(p, "rb") as fh:
                data = fh.read(limit + 1)
        except OSError:
            return None
        return data if len(data) <= limit else None

    raw = read(folder / MANIFEST, 1024 * 1024)
    if raw is None:
        return None
    try:
        manifest = json.loads(raw)
        digest = manifest["files"][name] if manifest.get("format") == CACHE_FORMAT else None
    except (ValueError, TypeError, KeyError, AttributeError, RecursionError):
        return None
    data = read(folder / name, MAX_MODULE_BYTES)
    if not isinstance(digest, str) or data is None or hashlib.sha256(data).hexdigest() != digest:
        return None
    return data


def _derived_source(path: Path, backend: str) -> tuple[Path, bytes]:
    """(cache file, verified bytes) of the generated ``backend`` module of spec ``path``, deriving
    the spec (and rewriting its cache entry) when the entry is missing or fails its manifest."""
    from . import api, files

    system, folder, name = _entry(path, backend)
    data = _cached(folder, name)
    if data is not None:
        return folder / name, data
    derivation = api.derive(path)
    sources = {n: t.encode() for n, t in derivation.sources().items()}
    manifest = {"format": CACHE_FORMAT, "cartan": __version__, "spec": system.source,
                "spec_sha256": system.digest, "code_sha256": code_digest(),
                "files": {n: hashlib.sha256(b).hexdigest() for n, b in sorted(sources.items())}}
    try:
        for n in list(sources) + [MANIFEST]:  # a link left in a damaged entry is removed, not followed
            if os.path.islink(folder / n):
                os.unlink(folder / n)
        with files.Staged() as staged:
            api.write(derivation, folder, staged=staged)
            staged.add(folder / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    except (OSError, CartanError) as exc:  # the file system's refusal, or cartan.files' check
        raise CartanError(f"error: cannot write the derived frame of {path} into the cache "
                          f"{folder} ({str(exc).removeprefix('error: ')}); set CARTAN_CACHE to a writable folder") from None
    return folder / name, sources[name]


def _derived(path: Path, backend: str) -> Path:
    """The generated module of spec ``path`` in the cache, deriving the spec if needed."""
    return _derived_source(path, backend)[0]


def _derived_module(path: Path, backend: str) -> ModuleType:
    target, data = _derived_source(path, backend)
    return _exec_bytes(data, target)


__all__ = ["load_frame", "cache_dir", "code_digest", "is_spec"]
