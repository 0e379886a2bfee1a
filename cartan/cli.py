"""cartan's command line (``cartan --help``): a thin layer over the library.

Installed as the ``cartan`` script; also ``python -m cartan`` and, in a checkout, ``python cli.py``.
"""

from __future__ import annotations

import argparse
import sys

HELP = """\
cartan derives Cartan moving frames from a YAML symmetry spec and generates numpy and torch
modules that make learned dynamics models equivariant by construction.

  cartan derive specs/car.yaml              write generated/car_numpy.py and car_torch.py
  cartan derive specs/*.yaml --report       also write docs/specs/<stem>.md (LaTeX derivation)
  cartan collect parking --transitions 100000 --policy goal --seed 0 -o data/parking.npz
  cartan experiment reacher [--quick]       the paper's Reacher experiment grid
"""


def _derive_parser(sub):
    p = sub.add_parser(
        "derive", help="solve specs and write generated modules",
        description="Solve each spec's moving frame in closed form, print a summary (dimensions, "
                    "gamma, gamma^-1, rho, the law, the singular set, the invariance check) and write "
                    "<stem>_numpy.py and <stem>_torch.py. Nothing is written unless every spec is valid.")
    p.add_argument("specs", nargs="+", metavar="SPEC", help="spec files (YAML), e.g. specs/car.yaml")
    p.add_argument("-o", "--out", default="generated", metavar="DIR",
                   help="output folder for the generated modules (default: generated/)")
    p.add_argument("--backend", choices=("numpy", "torch", "all"), default="all",
                   help="which modules to write (default: all)")
    p.add_argument("--report", nargs="?", const="docs/specs", default=None, metavar="DIR",
                   help="also write a Markdown derivation report per spec (default folder: docs/specs/)")
    p.add_argument("-q", "--quiet", action="store_true", help="print only the files written")
    return p


def cmd_derive(args) -> int:
    import cartan
    from cartan import codegen

    backends = codegen.BACKENDS if args.backend == "all" else (args.backend,)
    derivations, failed = [], []
    for path in args.specs:
        try:
            derivations.append(cartan.derive(path))
        except cartan.SpecError as exc:
            failed.append(exc)
    if failed:
        for exc in failed:
            print(exc.render(), file=sys.stderr)
        print(f"cartan: {len(failed)} of {len(args.specs)} spec(s) invalid; nothing was written", file=sys.stderr)
        return 2
    written = cartan.write(derivations, args.out, backends)
    if args.report is not None:
        from cartan import report

        written += report.write_reports(derivations, args.report)
    for d in derivations:
        if not args.quiet:
            print(d.summary())
    for path in written:
        print(f"wrote {path}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="cartan", description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _derive_parser(sub)
    from cartan import __version__

    parser.add_argument("--version", action="version", version=f"cartan {__version__}")
    try:
        from cartan.harness import commands
    except ImportError:  # the harness needs the optional environment packages
        commands = None
    if commands is not None:
        commands.add_parsers(sub)
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # recorded in experiment reports
    if args.command is None:
        parser.print_help()
        return 2
    from cartan.errors import CartanError

    try:
        return args.func(args) if hasattr(args, "func") else cmd_derive(args)
    except CartanError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cartan: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
