"""cartan's command line (``cartan --help``): a thin layer over the library.

Installed as the ``cartan`` script; also ``python -m cartan`` and, in a checkout, ``python cli.py``.
"""

from __future__ import annotations

import argparse
import sys
import traceback

DEFAULT_TIMEOUT = 120.0  # seconds per spec (cartan.api.DEFAULT_TIMEOUT; not imported: --help stays fast)
MAX_TIMEOUT = 1e6  # seconds (cartan.api.MAX_TIMEOUT): about 11.6 days, within every platform's timer

HELP = """\
cartan derives Cartan moving frames from a YAML symmetry spec and generates numpy and torch
modules that make learned dynamics models equivariant by construction.

  cartan derive specs/car.yaml              write generated/car_numpy.py and car_torch.py
  cartan derive specs/*.yaml --report       also write docs/specs/<stem>.md (LaTeX derivation)
  cartan collect parking -n 50000 --workers 2   write data/parking_goal_50000_seed0.npz
  cartan experiment parking --dataset data/parking_goal_50000_seed0.npz
  cartan experiment reacher [--quick]       the paper's Reacher experiment grid
  cartan discover gym:Swimmer-v5            find a simulator's symmetry and write its spec
"""


def _derive_parser(sub):
    p = sub.add_parser(
        "derive", help="solve specs and write generated modules",
        description="Solve each spec's moving frame in closed form, print a summary (dimensions, "
                    "gamma, gamma^-1, rho, the law, the singular set, the invariance check) and write "
                    "<stem>_numpy.py and <stem>_torch.py. Nothing is written unless every spec is valid; "
                    "modules and reports are written all or nothing.")
    p.add_argument("specs", nargs="+", metavar="SPEC", help="spec files (YAML), e.g. specs/car.yaml")
    p.add_argument("-o", "--out", default="generated", metavar="DIR",
                   help="output folder for the generated modules, made a package with an __init__.py "
                        "unless it has one (default: generated/)")
    p.add_argument("--backend", choices=("numpy", "torch", "all"), default="all",
                   help="which modules to write (default: all)")
    p.add_argument("--report", nargs="?", const="docs/specs", default=None, metavar="DIR",
                   help="also write a Markdown derivation report per spec (default folder: docs/specs/)")
    p.add_argument("-q", "--quiet", action="store_true", help="print only the files written")
    p.add_argument("--timeout", type=_seconds, default=DEFAULT_TIMEOUT, metavar="SECONDS",
                   help=f"time budget per spec (default: {DEFAULT_TIMEOUT:g}; 0: none); a spec that runs out "
                        f"is refused, naming the step that was running")
    return p


def _seconds(text):
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0 <= value <= MAX_TIMEOUT:  # NaN fails too
        raise argparse.ArgumentTypeError(f"expected a number of seconds from 0 to {MAX_TIMEOUT:.0f} "
                                         f"(0: no limit), got {text!r}")
    return value


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``cartan CMD: error: MESSAGE (see cartan CMD --help)``,
    exit status 2 (argparse's own prints the whole usage first)."""

    def error(self, message):
        sys.stderr.write(printable(f"{self.prog}: error: {message} (see {self.prog} --help)") + "\n")
        sys.exit(2)


def printable(text: str, keep: str = "\n") -> str:
    """``text`` with every character that is not printable (control characters, ESC sequences,
    carriage returns, bidirectional overrides) escaped as Python writes it (``\\x1b``), except
    those in ``keep``: what cartan prints cannot clear the screen or fake lines."""
    if text.isprintable():
        return text
    return "".join(ch if ch.isprintable() or ch in keep else repr(ch)[1:-1] for ch in text)


class _Escaping:
    """A text stream that writes :func:`printable` text to ``stream`` (cartan's standard output
    while a command runs)."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        self._stream.write(printable(text, "\n\t"))
        return len(text)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def cmd_derive(args) -> int:
    from pathlib import Path

    import cartan
    from cartan import api, codegen, files, report

    backends = codegen.BACKENDS if args.backend == "all" else (args.backend,)
    for spec_file, stem in api.module_stems(args.specs).items():  # two specs, one stem: refused here
        if stem != Path(spec_file).stem:
            print(printable(f"note: {spec_file}: {Path(spec_file).stem!r} is not a Python module name; "
                            f"writing {stem}_*.py", ""), file=sys.stderr)
    for folder in (args.out, args.report):  # a file, a device, a path through a file: refused before solving
        if folder is not None:
            files.check_folder(folder)
    derivations, failed = [], []
    with files.Staged() as staged:  # modules and reports: all written, or none
        for path in args.specs:
            try:
                derivations.append(cartan.derive(path, timeout=args.timeout or None))
            except cartan.SpecError as exc:
                failed.append(exc)
        if failed:
            for exc in failed:
                print(printable(exc.render()), file=sys.stderr)
            print(f"cartan: {len(failed)} of {len(args.specs)} spec(s) invalid; nothing was written", file=sys.stderr)
            return 2
        written = cartan.write(derivations, args.out, backends, staged)
        if args.report is not None:
            written += report.write_reports(derivations, args.report, staged)
    for d in derivations:
        if not args.quiet:
            print(d.summary())
    for path in written:
        print(f"wrote {path}")
    return 0


def main(argv=None) -> int:
    """Run one command. Exit status: 0 done, 2 a user mistake (a message naming file, key and
    line), 1 an internal error (one line; the traceback only with --debug), 130 interrupted."""
    parser = _Parser(prog="cartan", description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    from cartan import __version__

    parser.add_argument("--version", action="version", version=f"cartan {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _derive_parser(sub)
    try:
        from cartan.harness import commands
    except ImportError:  # the harness needs the optional environment packages
        commands = None
    if commands is not None:
        commands.add_parsers(sub)
        from cartan.harness import plan_commands; plan_commands.add_parser(sub)  # noqa: E702
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # recorded in experiment reports
    if args.command is None:
        parser.print_help()
        return 2
    from cartan.errors import CartanError

    stdout = sys.stdout
    sys.stdout = _Escaping(stdout)  # text from specs and results reaches the terminal escaped
    try:
        return args.func(args) if hasattr(args, "func") else cmd_derive(args)
    except CartanError as exc:
        print(printable(str(exc)), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cartan: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # the file system refused something: not a bug, say what and where
        where = f": {exc.filename}" if exc.filename else ""
        print(printable(f"cartan: error: {exc.strerror or exc}{where}", ""), file=sys.stderr)
        return 2
    except Exception as exc:
        if args.debug:
            traceback.print_exc()
        print(printable(f"cartan: internal error ({type(exc).__name__}: {_one_line(exc)}), please report "
                        f"it; rerun with --debug for the traceback", ""), file=sys.stderr)
        return 1
    finally:
        sys.stdout = stdout


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 200 else text[:197] + "..."


if __name__ == "__main__":
    sys.exit(main())
