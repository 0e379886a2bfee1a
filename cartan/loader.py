"""One way to get a frame module: :func:`load_frame`.

A frame is a generated module satisfying :class:`cartan.contract.Frame`. ``load_frame`` takes

* a spec (``.yaml``/``.yml``): derived once into a cache folder keyed by cartan's version, the
  spec's content digest (blocks included) and its project-relative name, then imported from
  there;
* a generated file (``.py``, or any path that exists): imported by file;
* an importable module name (``mypkg.frames.car_torch``);
* a module object (checked and returned).

Files are imported under a name made of their stem and a hash of their location and content,
so two files with the same stem never collide, an unchanged file is imported once and an edited
one afresh. Whatever the source,
the module is checked against the contract and a :class:`~cartan.errors.CartanError` lists the
names it lacks.

The cache folder is ``$CARTAN_CACHE``, else ``$XDG_CACHE_HOME/cartan``, else ``~/.cache/cartan``.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

from . import __version__, contract
from .codegen import BACKENDS
from .errors import CartanError
from .files import module_stem

SPEC_SUFFIXES = (".yaml", ".yml")


def cache_dir() -> Path:
    """Where derived specs are kept (see the module docstring)."""
    if os.environ.get("CARTAN_CACHE"):
        return Path(os.environ["CARTAN_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "cartan"


def load_frame(frame, backend: str = "torch") -> ModuleType:
    """The frame module for ``frame`` (a spec, a generated file, a module name or a module).

    ``backend`` picks the module derived from a spec, and must match the ``BACKEND`` of a
    module given otherwise. Raises :class:`~cartan.errors.CartanError` (a
    :class:`~cartan.errors.SpecError` for a bad spec) when no valid frame module results.
    """
    if backend not in BACKENDS:
        raise CartanError(f"error: unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if isinstance(frame, ModuleType):
        module, where = frame, frame.__name__
    else:
        text = os.fspath(frame)
        path = Path(text)
        if path.suffix in SPEC_SUFFIXES:
            module, where = _import_file(_derived(path, backend)), text
        elif path.suffix == ".py" or path.exists() or os.sep in text or "/" in text:
            if not path.is_file():
                raise CartanError(f"error: frame file {text} does not exist")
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


def _import_file(path: Path) -> ModuleType:
    key = hashlib.sha256(str(path.resolve()).encode() + b"\0" + path.read_bytes())
    name = f"_cartan_frame_{path.stem}_{key.hexdigest()[:16]}"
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


def _derived(path: Path, backend: str) -> Path:
    """The generated module of spec ``path`` in the cache, deriving the spec if needed."""
    from . import api, spec

    system = spec.load(path)
    # the module's text depends on the spec's content and on its name (in the header and SPEC)
    key = hashlib.sha256(f"{system.digest}\n{system.source}".encode()).hexdigest()[:32]
    folder = cache_dir() / __version__ / key
    target = folder / f"{module_stem(system.stem)}_{backend}.py"
    if not target.is_file():
        derivation = api.derive(path)
        try:
            api.write(derivation, folder)
        except (OSError, CartanError) as exc:  # the file system's refusal, or cartan.files' check
            raise CartanError(f"error: cannot write the derived frame of {path} into the cache "
                              f"{folder} ({str(exc).removeprefix('error: ')}); set CARTAN_CACHE to a writable folder") from None
    return target


__all__ = ["load_frame", "cache_dir"]
