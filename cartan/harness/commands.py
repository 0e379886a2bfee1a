"""``cartan collect`` and ``cartan experiment``: the harness's command-line entry points.

``add_parsers(subparsers)`` registers both commands on the CLI's subparsers (``cli.py`` calls
it). Heavy modules (torch, gymnasium, highway-env, matplotlib) are imported inside the command
functions only, so ``cartan --help`` stays fast. Bad input raises ``CartanError`` (one line,
exit status 2 from the CLI).
"""

from __future__ import annotations

import sys
from pathlib import Path

from cartan.errors import CartanError

__all__ = ["add_parsers", "cmd_collect", "cmd_experiment"]

# Known names, listed here so that parsing needs no heavy import; the commands check them
# against the registries again.
ENV_NAMES = ("parking", "reacher", "reacher_v5")


def _positive_int(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _int_list(text: str) -> tuple[int, ...]:
    import argparse

    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def _fraction_list(text: str) -> tuple[float, ...]:
    import argparse

    if text.strip().lower() in ("", "none"):
        return ()
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated fractions, got {text!r}") from None
    if any(not 0.0 < v <= 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"fractions must lie in (0, 1], got {text!r}")
    return values


def add_parsers(subparsers) -> None:
    """Register ``collect`` and ``experiment`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "collect", help="collect a transition dataset from an environment",
        description="Run a behaviour policy in an environment and write the transitions "
                    "(x, u, x_next, episode, flags, meta) to an .npz file.")
    p.add_argument("env", metavar="ENV", help=f"environment: {', '.join(ENV_NAMES)}")
    p.add_argument("--transitions", "-n", type=_positive_int, default=100_000, metavar="N",
                   help="number of transitions (default: 100000)")
    p.add_argument("--policy", default="goal", metavar="P",
                   help="behaviour policy: goal or random (default: goal)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="collection seed (default: 0)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="W",
                   help="processes running episodes (same data for any W; default: 1)")
    p.add_argument("-o", "--out", default=None, metavar="FILE",
                   help="output .npz (default: data/<env>_<policy>_<N>_seed<S>.npz)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect)

    e = subparsers.add_parser(
        "experiment", help="the paper's baseline-vs-symmetric experiment grid",
        description="Collect (or reuse a cached) dataset, split it by episode, train the "
                    "baseline and symmetric models (and the joint-frame model for parking) at "
                    "1-3 hidden layers over several seeds, and write CSVs, plots and Markdown "
                    "tables under docs/results/<env>/ (or --out).")
    e.add_argument("env", metavar="ENV", help=f"environment: {', '.join(ENV_NAMES)}")
    e.add_argument("--quick", action="store_true",
                   help="a tiny version of the grid (seconds; for smoke tests)")
    e.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: docs/results/<env>/, or .../quick with --quick)")
    e.add_argument("--seeds", type=_positive_int, default=None, metavar="K",
                   help="seeds per configuration (default: 4)")
    e.add_argument("--updates", type=_positive_int, default=None, metavar="N",
                   help="parameter updates per run (default: per environment)")
    e.add_argument("--transitions", type=_positive_int, default=None, metavar="N",
                   help="dataset size (default: per environment)")
    e.add_argument("--workers", type=_positive_int, default=None, metavar="W",
                   help="training processes (default: min(2, CPUs); 1 with --quick)")
    e.add_argument("--depths", type=_int_list, default=None, metavar="LIST",
                   help="hidden-layer counts, comma-separated (default: 1,2,3)")
    e.add_argument("--eval-every", type=_positive_int, default=None, metavar="K",
                   help="evaluate the test error every K updates (default: per environment)")
    e.add_argument("--batch-size", type=_positive_int, default=256, metavar="B",
                   help="minibatch size (default: 256)")
    e.add_argument("--fractions", type=_fraction_list, default=None, metavar="LIST",
                   help="training-set fractions of the data-efficiency sweep (default: "
                        "0.01,0.1,1; 'none' to skip)")
    e.add_argument("--efficiency-depths", type=_int_list, default=(1,), metavar="LIST",
                   help="depths of the data-efficiency sweep (default: 1)")
    e.add_argument("--data-dir", default="data", metavar="DIR",
                   help="where datasets are cached (default: data/)")
    e.add_argument("--dataset", default=None, metavar="FILE",
                   help="use this .npz dataset instead of collecting one")
    e.add_argument("--data-seed", type=int, default=0, metavar="S",
                   help="collection seed of the dataset (default: 0)")
    e.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    e.set_defaults(func=cmd_experiment)


def _check_env(name: str, valid) -> None:
    if name not in valid:
        raise CartanError(f"cartan: unknown environment {name!r}; valid: {', '.join(valid)}")


def cmd_collect(args) -> int:
    from cartan.harness import data, envs, policies

    _check_env(args.env, envs.env_names())
    if args.policy not in policies.policy_names():
        raise CartanError(f"cartan: unknown policy {args.policy!r}; valid: "
                          f"{', '.join(policies.policy_names())}")
    out = args.out or f"data/{args.env}_{args.policy}_{args.transitions}_seed{args.seed}.npz"
    try:
        path = data.collect(args.env, args.transitions, args.policy, args.seed, out,
                            progress=not args.quiet, workers=args.workers)
    except OSError as exc:
        raise CartanError(f"cartan: cannot write {out}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise CartanError(f"cartan: {exc}") from None
    print(f"wrote {path}")
    return 0


def _command_line(args) -> str:
    """The command as typed (cli.main records its argv on the parsed arguments)."""
    import shlex

    argv = getattr(args, "argv", None)
    return "cartan " + shlex.join(argv) if argv else f"cartan experiment {args.env}"


def cmd_experiment(args) -> int:
    from cartan.harness import data, experiment

    _check_env(args.env, experiment.env_names())
    if args.dataset is not None:
        try:
            ds = data.load(args.dataset)
        except FileNotFoundError:
            raise CartanError(f"cartan: dataset {args.dataset} does not exist") from None
        except (data.DataError, OSError) as exc:
            raise CartanError(f"cartan: cannot read dataset: {exc}") from None
        if ds.meta.get("env") != args.env:
            raise CartanError(f"cartan: dataset {args.dataset} holds {ds.meta.get('env')!r} "
                              f"data, not {args.env!r}")
    try:
        summary = experiment.run_experiment(
            args.env, quick=args.quick, out_dir=args.out, seeds=args.seeds,
            depths=args.depths, updates=args.updates, transitions=args.transitions,
            workers=args.workers, eval_every=args.eval_every, batch_size=args.batch_size,
            fractions=args.fractions, efficiency_depths=args.efficiency_depths,
            data_dir=args.data_dir, dataset=args.dataset, data_seed=args.data_seed,
            progress=not args.quiet, command=_command_line(args))
    except data.DataError as exc:
        raise CartanError(f"cartan: cannot read dataset: {exc}") from None
    except (FileNotFoundError, ValueError) as exc:
        raise CartanError(f"cartan: {exc}") from None
    out = Path(summary["out_dir"])
    if not args.quiet:
        print((out / "results.md").read_text().split("## Equivariance")[0].rstrip())
    print(f"wrote {out}/results.md, runs.csv, learning_curves.png, data_efficiency.csv/.png/.md, "
          "summary.json", file=sys.stdout)
    return 0
