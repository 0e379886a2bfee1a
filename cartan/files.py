"""Writing a command's files all or nothing.

The interface::

    with Staged() as st:          # SIGINT and SIGTERM handlers are installed for the block
        st.add(out / "a.py", text)        # str (UTF-8, "\\n" newlines) ...
        st.add(out / "b.npz", writer)     # ... bytes, or a function writing to a binary file
    # leaving the block normally commits: every file is in place; raising leaves everything as it was

- :meth:`Staged.add` only checks and records; nothing touches the disk before the block ends.
  A target that exists and is not a regular file (a folder, device node, FIFO, socket, a symbolic
  link to one of these, a dangling link) or a folder path through something that is not a folder is
  refused at once with a :class:`CartanError` naming it; so is the same target added twice. A
  symbolic link to a regular file is followed: the file it points to is replaced, the link stays.
- At the end of the block, missing folders are created, each file is written to a hidden
  ``.<name>.<random>.tmp`` next to its target and flushed to disk, and only when all are written
  are they renamed onto their targets. An error (an ``OSError`` becomes a :class:`CartanError`
  naming the path), SIGINT or SIGTERM before the renames removes the temporary files and the
  folders it created; a signal during the renames (microseconds) is held until they are done.
- SIGTERM inside the block prints one line, ``cartan: terminated``, and raises
  :class:`Terminated` (a ``SystemExit`` with status 143, so no traceback); SIGINT raises
  ``KeyboardInterrupt`` as usual. Handlers are installed only in the main thread and only over
  the default ones, and are restored when the block ends.

:func:`write_all` adds a dict of files to a given block, or writes them in a block of their own.
:func:`check_target` is the check of ``add`` on its own, and :func:`check_folder` its folder part,
for a command that should refuse a bad output path before it starts long work.
:func:`module_stem` decides the module name stem of a spec file (see its docstring).
"""

from __future__ import annotations

import os
import re
import secrets
import signal
import stat
import threading
import unicodedata
from pathlib import Path
from typing import BinaryIO, Callable, Union

from .errors import CartanError

Data = Union[str, bytes, Callable[[BinaryIO], None]]

_KINDS = [(stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket")]


class Terminated(SystemExit):
    """SIGTERM arrived inside a :class:`Staged` block: exit status 143 (128 + 15), no traceback."""

    def __init__(self):
        super().__init__(128 + signal.SIGTERM)


def _kind(mode: int) -> str:
    return next((text for test, text in _KINDS if test(mode)), "not a regular file")


def check_target(path: str | os.PathLike) -> Path:
    """Refuse ``path`` as an output file unless it is absent or a regular file (or a link to one).

    Also refuses a path whose nearest existing folder is not a folder or is not writable. Writes
    nothing; raises :class:`CartanError`. Returns the path that will be replaced (links resolved).
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        if os.path.islink(path):
            raise CartanError(f"error: cannot write {path}: it is a dangling symbolic link") from None
        st = None
    except OSError as exc:
        raise CartanError(f"error: cannot write {path}: {exc.strerror}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        link = " (through a symbolic link)" if os.path.islink(path) else ""
        raise CartanError(f"error: cannot write {path}: it is {_kind(st.st_mode)}{link}; "
                          "cartan writes only regular files")
    real = Path(os.path.realpath(path))
    _check_folder(real.parent, f"cannot write {path}")
    return real


def check_folder(folder: str | os.PathLike) -> None:
    """Refuse ``folder`` as an output folder unless it is a writable folder or can be made in
    one (the folder part of :func:`check_target`). Writes nothing; raises :class:`CartanError`."""
    _check_folder(Path(os.path.realpath(folder)), f"cannot write into {folder}")


def _check_folder(folder: Path, what: str) -> None:
    while not os.path.lexists(folder):
        folder = folder.parent
    if not folder.is_dir():
        raise CartanError(f"error: {what}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CartanError(f"error: {what}: the folder {folder} is not writable")


class Staged:
    """A set of files written all or nothing when the ``with`` block ends (see the module docstring)."""

    def __init__(self):
        self._files: dict[Path, tuple[Path, Data]] = {}  # resolved target -> (target as given, data)
        self._old_handlers: dict[int, object] = {}
        self._hold = False
        self._held: int | None = None

    def add(self, path: str | os.PathLike, data: Data) -> Path:
        """Stage ``data`` for ``path``; returns ``path``. Raises :class:`CartanError` for a bad target."""
        path = Path(path)
        real = check_target(path)
        if real in self._files:
            raise CartanError(f"error: {path} would be written twice by this command "
                              f"(also as {self._files[real][0]})")
        self._files[real] = (path, data)
        return path

    # --- signals ------------------------------------------------------------------------
    def __enter__(self) -> "Staged":
        if threading.current_thread() is threading.main_thread():
            for signum, default in ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, signal.SIG_DFL)):
                if signal.getsignal(signum) is default:
                    self._old_handlers[signum] = signal.signal(signum, self._on_signal)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._commit()
        finally:
            for signum, handler in self._old_handlers.items():
                signal.signal(signum, handler)
            self._old_handlers.clear()

    def _on_signal(self, signum, frame) -> None:
        if self._hold:
            self._held = signum
        else:
            _raise(signum)

    # --- writing ------------------------------------------------------------------------
    def _commit(self) -> None:
        made: list[Path] = []  # folders created, outermost first
        temps: list[Path] = []  # temporary files, in the order of self._files
        try:
            for real, (shown, data) in self._files.items():
                _make_folders(real.parent, shown, made)
                _write_temp(real, shown, data, temps)
            self._hold = True  # from here a signal waits until every file is renamed
            for tmp, (real, (shown, _)) in zip(temps, self._files.items()):
                try:
                    os.replace(tmp, real)
                except OSError as exc:
                    raise CartanError(f"error: cannot write {shown}: {exc.strerror}") from None
        except BaseException:
            self._hold = True  # and a second signal must not interrupt the clean-up
            for tmp in temps:
                _unlink(tmp)
            for folder in reversed(made):
                try:
                    folder.rmdir()
                except OSError:
                    pass
            self._held = None
            raise
        finally:
            self._hold = False
        held, self._held = self._held, None
        if held is not None:
            _raise(held)


def _raise(signum: int):
    if signum == signal.SIGTERM:
        os.write(2, b"cartan: terminated\n")
        raise Terminated()
    raise KeyboardInterrupt


def _make_folders(folder: Path, shown: Path, made: list[Path]) -> None:
    missing = []
    while not os.path.lexists(folder):
        missing.append(folder)
        folder = folder.parent
    for f in reversed(missing):
        try:
            f.mkdir()
        except OSError as exc:
            raise CartanError(f"error: cannot write {shown}: cannot create the folder {f} ({exc.strerror})") from None
        made.append(f)


def _write_temp(real: Path, shown: Path, data: Data, temps: list[Path]) -> None:
    """Write ``data`` to a new hidden file next to ``real``, recorded in ``temps`` before it exists."""
    while True:
        tmp = real.with_name(f".{real.name}.{secrets.token_hex(8)}.tmp")
        temps.append(tmp)
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            break
        except FileExistsError:
            temps.pop()
        except OSError as exc:
            temps.pop()
            raise CartanError(f"error: cannot write {shown}: {exc.strerror} (in the folder {real.parent})") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            if isinstance(data, str):
                fh.write(data.encode("utf-8"))
            elif isinstance(data, bytes):
                fh.write(data)
            else:
                data(fh)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise CartanError(f"error: cannot write {shown}: {exc.strerror}") from None


def _unlink(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def write_all(files: dict, staged: Staged | None = None) -> list[Path]:
    """Write ``{path: data}`` all or nothing now, or add it to ``staged`` (written when that block
    ends). Returns the paths."""
    if staged is not None:
        return [staged.add(path, data) for path, data in files.items()]
    with Staged() as st:
        return write_all(files, st)


def write_atomic(path: str | os.PathLike, data: Data) -> Path:
    """Write one file all or nothing (``write_all`` of one file); returns its path."""
    return write_all({Path(path): data})[0]


def module_stem(file_stem: str) -> str:
    """The stem of the module names ``<stem>_numpy`` / ``<stem>_torch`` for a spec file's stem.

    A stem that is an ASCII Python identifier is kept (``class`` too: ``class_numpy`` is a valid
    module name). Otherwise characters are reduced to ASCII (``é`` -> ``e``, ``ﬁ`` -> ``fi``; one
    with no ASCII form is dropped), every ASCII character that cannot be in an identifier becomes
    ``_`` and a leading digit gets a ``_`` in front: ``my-car`` -> ``my_car``, ``2d`` -> ``_2d``.
    A stem with no ASCII letter or digit left is refused (:class:`CartanError`). Callers tell the
    user when the stem was changed.
    """
    if file_stem.isascii() and file_stem.isidentifier():
        return file_stem
    ascii_stem = unicodedata.normalize("NFKD", file_stem).encode("ascii", "ignore").decode()
    stem = re.sub(r"[^A-Za-z0-9_]", "_", ascii_stem)
    if not re.search(r"[A-Za-z0-9]", stem):
        raise CartanError(f"error: cannot make a Python module name from the spec file name {file_stem!r}; "
                          "rename the file (letters, digits and _)")
    return "_" + stem if stem[0].isdigit() else stem
