"""``cartan collect``, ``cartan experiment`` and ``cartan check-symmetry``: the harness's
command-line entry points.

``add_parsers(subparsers)`` registers the commands on the CLI's subparsers (``cli.py`` calls
it). Heavy modules (torch, gymnasium, highway-env, matplotlib) are imported inside the command
functions only, so ``cartan --help`` stays fast; the defaults it shows come from
:mod:`cartan.harness.config` (standard library only). Bad input raises ``CartanError`` (one line,
exit status 2 from the CLI).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from cartan.errors import CartanError
from cartan.harness.config import (ARMS, DEFAULT_ARMS, ENV_DEFAULTS, GYM_PREFIX,
                                   ExperimentConfig, TrainConfig)

__all__ = ["add_parsers", "cmd_collect", "cmd_experiment", "cmd_check_symmetry",
           "cmd_discover", "experiment_config"]

E, T = ExperimentConfig, TrainConfig  # --help shows the dataclasses' own defaults


def _csv(values) -> str:
    return ",".join(f"{v:g}" for v in values)


def _positive_int(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _integers(text: str, minimum: int, what: str) -> tuple[int, ...]:
    """Comma-separated integers, each at least ``minimum`` (``what`` names them in the error)."""
    import argparse

    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < minimum:
        raise argparse.ArgumentTypeError(f"expected {what} integers, got {text!r}")
    return values


def _int_list(text: str) -> tuple[int, ...]:
    return _integers(text, 1, "positive")


def _float(text: str, minimum: float, strict: bool) -> float:
    import argparse
    import math

    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < minimum or (strict and value == minimum):
        kind = "positive" if strict else "non-negative"
        raise argparse.ArgumentTypeError(f"expected a {kind} number, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    return _float(text, 0.0, strict=True)


def _nonnegative_float(text: str) -> float:
    return _float(text, 0.0, strict=False)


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


def _name_list(text: str) -> tuple[str, ...]:
    import argparse

    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated names, got {text!r}")
    return values


def _seed_list(text: str) -> tuple[int, ...]:
    return _integers(text, 0, "non-negative")


def _fraction_open(text: str) -> float:
    import argparse

    value = _nonnegative_float(text)
    if value >= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}")
    return value


def _scale_list(text: str) -> dict:
    import argparse

    scales = {}
    for item in (t.strip() for t in text.split(",") if t.strip()):
        name, _, value = (part.strip() for part in item.partition("="))
        try:
            if not name:
                raise argparse.ArgumentTypeError(item)
            scales[name] = _nonnegative_float(value)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"expected NAME=SCALE items with a non-negative "
                                             f"scale, got {item!r}") from None
    return scales


MAX_JSON_DEPTH = 16  # nesting of an option's JSON value (gymnasium keyword arguments are flat)


def _json_object(text: str) -> dict:
    """``--env-kwargs``: a JSON object (RFC 8259: no NaN or Infinity), nested at most
    MAX_JSON_DEPTH levels, its numbers finite."""
    import argparse
    import json

    def constant(name):
        raise ValueError(f"{name} is not JSON (write a number)")

    try:
        value = json.loads(text, parse_constant=constant)
    except RecursionError:
        raise argparse.ArgumentTypeError(f"expected a JSON object; this one is nested too deeply "
                                         f"(at most {MAX_JSON_DEPTH} levels)") from None
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {_shown(text)} "
                                         f"({str(exc).splitlines()[0][:120]})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object ({{...}}), got {_shown(text)}")
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if depth > MAX_JSON_DEPTH:
            raise argparse.ArgumentTypeError(f"expected a JSON object; this one is nested too deeply "
                                             f"(at most {MAX_JSON_DEPTH} levels)")
        if isinstance(item, float) and not math.isfinite(item):
            raise argparse.ArgumentTypeError(f"expected a JSON object of finite numbers; {_shown(text)} "
                                             f"holds a number that is not a finite number (a float64)")
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else ()
        stack.extend((child, depth + 1) for child in children)
    return value


def _shown(text: str, limit: int = 80) -> str:
    shown = repr(text)
    return shown if len(shown) <= limit else shown[: limit - 4] + "...'"


# gymnasium.make's own keyword arguments, and what each takes
MAKE_KWARGS = {"max_episode_steps": int, "autoreset": bool, "apply_api_compatibility": bool,
               "disable_env_checker": bool, "render_mode": (str, type(None))}


def check_env_kwargs(env_id: str, kwargs: dict) -> dict:
    """``kwargs`` for ``gymnasium.make(env_id, **kwargs)``, checked before anything is made: each
    key one that make() or the environment's constructor takes, each value of the type of the
    default it replaces (a number for a float, a whole number for an int, true/false for a bool,
    a string for a string, a list for a tuple or list, an object for a dict); keys whose default
    is None or that have no default are passed as given. Raises CartanError naming the key."""
    import inspect

    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    def fail(key, value, expected):
        shown = repr(value) if not isinstance(value, (list, dict)) else f"a {type(value).__name__}"
        raise CartanError(f"cartan: --env-kwargs: {key!r} is {shown[:80]}; expected {expected} "
                          f"(gymnasium.make({env_id!r}, ...))")

    try:
        spec = gym.spec(env_id)
        creator = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
        signature = inspect.signature(creator)
    except Exception:  # an unknown id is reported when the environment is made; nothing to check against
        return kwargs
    params = {k: p for k, p in signature.parameters.items() if k != "self"}
    open_ended = any(p.kind == p.VAR_KEYWORD for p in params.values())
    registered = dict(spec.kwargs or {})
    for key, value in kwargs.items():
        if key in MAKE_KWARGS:
            want = MAKE_KWARGS[key]
            ok = isinstance(value, want) and not (want is int and isinstance(value, bool))
            if not ok:
                fail(key, value, {int: "a whole number", bool: "true or false"}.get(want, "a string or null"))
            continue
        if key not in params and key not in registered:
            if open_ended:
                continue
            names = ", ".join(sorted(set(params) | set(registered) | set(MAKE_KWARGS)))
            raise CartanError(f"cartan: --env-kwargs: {key!r} is not a keyword argument of {env_id} "
                              f"(it takes {names})")
        default = registered.get(key, params[key].default if key in params else None)
        if default is None or default is inspect.Parameter.empty:
            continue
        if isinstance(default, bool):
            if not isinstance(value, bool):
                fail(key, value, "true or false")
        elif isinstance(default, int):
            if not isinstance(value, int) or isinstance(value, bool):
                fail(key, value, "a whole number")
        elif isinstance(default, float):
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not _finite(value):
                fail(key, value, "a number")
        elif isinstance(default, str):
            if not isinstance(value, str):
                fail(key, value, "a string")
        elif isinstance(default, (tuple, list)):
            if not isinstance(value, list):
                fail(key, value, "a list")
        elif isinstance(default, dict):
            if not isinstance(value, dict):
                fail(key, value, "a JSON object")
    return kwargs


def _finite(value) -> bool:
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


ENV_HELP = (f"environment: {', '.join(ENV_DEFAULTS)}, or gym:<ID> (any gymnasium environment "
            "id, with --spec) e.g. gym:HalfCheetah-v5")


def _env_arguments(p) -> None:
    p.add_argument("env", metavar="ENV", help=ENV_HELP)
    p.add_argument("--spec", default=None, metavar="SPEC",
                   help="for gym:<ID>: a cartan spec whose state is the environment's "
                        "observation vector and whose control is its action vector, in order")
    p.add_argument("--env-kwargs", type=_json_object, default=None, metavar="JSON",
                   help="for gym:<ID>: keyword arguments of gymnasium.make, a JSON object, e.g. "
                        "'{\"exclude_current_positions_from_observation\": false}'")


def add_parsers(subparsers) -> None:
    """Register ``collect``, ``experiment`` and ``check-symmetry`` on an argparse subparsers
    object."""
    p = subparsers.add_parser(
        "collect", help="collect a transition dataset from an environment",
        description="Run a behaviour policy in an environment and write the transitions to an "
                    ".npz file: arrays x, u, x_next, episode, terminated, truncated and a JSON "
                    "meta record (format: docs/data.md).")
    _env_arguments(p)
    p.add_argument("--transitions", "-n", type=_positive_int, default=100_000, metavar="N",
                   help="number of transitions (default: 100000)")
    p.add_argument("--policy", default=None, metavar="P",
                   help="behaviour policy: goal (parking, reacher), random, or sac (the replay "
                        "buffer of a Soft Actor-Critic agent trained from scratch: reacher, "
                        "reacher_v5, ant, gym:<ID>) (default: goal; random for ant and gym:<ID>)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="collection seed (default: 0)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="W",
                   help="processes running episodes (same data for any W; default: 1)")
    p.add_argument("-o", "--out", default=None, metavar="FILE",
                   help="output .npz (default: data/<env>_<policy>_<N>_seed<S>.npz, the file "
                        "`cartan experiment` looks for)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect)

    e = subparsers.add_parser(
        "experiment", help="the paper's experiment grid, with and without symmetry",
        description="Collect (or reuse cached) datasets, one per data source and dataset "
                    "seed, split each by episode into train/validation/test, train every arm "
                    "(baseline, symmetric, augmented, ensemble, ensemble_symmetric; joint for "
                    "parking) at 1-3 hidden layers over several seeds with early stopping on "
                    "validation, measure the selected checkpoints on test (one-step, rollout, "
                    "per-component, NLL, equivariance in range and wide), and write CSVs, "
                    "plots, Markdown tables, summary.json and the selected weights of every run "
                    "(models/<run>.pt) under docs/results/<env>/ (quick runs and gym:<ID>: "
                    "runs/<env>[-quick]/; or --out).")
    _env_arguments(e)
    e.add_argument("--quick", action="store_true",
                   help="a tiny version of the grid (seconds; for smoke tests)")
    e.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: docs/results/<env>/; runs/<env>-quick/ with "
                        "--quick; runs/gym_<ID>/ for gym:<ID>)")
    e.add_argument("--seeds", type=_positive_int, default=None, metavar="K",
                   help=f"seeds per configuration (default: {E.seeds})")
    e.add_argument("--updates", type=_positive_int, default=None, metavar="N",
                   help="cap on parameter updates per run; early stopping usually ends a run "
                        "before (default: per environment, e.g. "
                        f"{ENV_DEFAULTS['reacher'].updates})")
    e.add_argument("--transitions", type=_positive_int, default=None, metavar="N",
                   help="dataset size (default: per environment)")
    e.add_argument("--workers", type=_positive_int, default=None, metavar="W",
                   help="training processes (same results for any W; default: min(2, CPUs); "
                        "1 with --quick)")
    e.add_argument("--depths", type=_int_list, default=None, metavar="LIST",
                   help=f"hidden-layer counts, comma-separated (default: {_csv(E.depths)})")
    e.add_argument("--width", type=_positive_int, default=None, metavar="W",
                   help="hidden units per layer (default: per environment)")
    e.add_argument("--eval-every", type=_positive_int, default=None, metavar="K",
                   help=f"evaluate the validation error every K updates (default: "
                        f"{T.eval_every}, or updates/20 when that is smaller)")
    e.add_argument("--batch-size", type=_positive_int, default=None, metavar="B",
                   help=f"minibatch size of the deterministic arms (default: {T.batch_size}; "
                        f"the ensembles use {E.ensemble_batch_size} per member)")
    e.add_argument("--lr", type=_positive_float, default=None, metavar="LR",
                   help=f"Adam learning rate (default: {T.lr:g})")
    e.add_argument("--weight-decay", type=_nonnegative_float, default=None, metavar="WD",
                   help=f"Adam weight decay (default: {T.weight_decay:g})")
    e.add_argument("--fractions", type=_fraction_list, default=None, metavar="LIST",
                   help=f"training-set fractions of the data-efficiency sweep (default: "
                        f"{_csv(E.fractions)}; 'none' to skip)")
    e.add_argument("--efficiency-depths", type=_int_list, default=None, metavar="LIST",
                   help=f"depths of the data-efficiency sweep (default: {_csv(E.efficiency_depths)})")
    e.add_argument("--arms", type=_name_list, default=None, metavar="LIST",
                   help=f"arms, comma-separated, of {', '.join(ARMS)} (default: "
                        f"{', '.join(DEFAULT_ARMS)}, and joint for parking)")
    e.add_argument("--sources", type=_name_list, default=None, metavar="LIST",
                   help="data sources (behaviour policies), comma-separated; the first is the "
                        "main dataset's (default: per environment, e.g. goal,random)")
    e.add_argument("--data-seeds", type=_seed_list, default=None, metavar="LIST",
                   help=f"dataset (collection) seeds, comma-separated; the first is the main "
                        f"dataset's (default: {_csv(E.data_seeds)})")
    e.add_argument("--patience", type=_positive_int, default=None, metavar="P",
                   help=f"early stopping: evaluations without a relative improvement above "
                        f"--min-improvement (default: {T.patience})")
    e.add_argument("--min-improvement", type=_fraction_open, default=None, metavar="F",
                   help=f"early stopping: relative improvement on the best validation error "
                        f"that counts (default: {T.min_improvement:g})")
    e.add_argument("--flush-denormals", action="store_true", default=None,
                   help="flush float32 subnormals to zero while training: about 2x faster "
                        "updates late in long runs (benchmarks/denormals.py), not "
                        "bit-identical to the default IEEE arithmetic")
    e.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="run the grid in local processes (default) or as Ray tasks (needs the "
                        "optional extra cartan[ray])")
    e.add_argument("--address", default=None, metavar="ADDR",
                   help="with --executor ray: the address of an existing Ray cluster (default: "
                        "ray.init() on this machine)")
    e.add_argument("--data-dir", default="data", metavar="DIR",
                   help="where datasets are cached (default: data/)")
    e.add_argument("--dataset", default=None, metavar="FILE",
                   help="use this .npz dataset (e.g. from `cartan collect`) instead of "
                        "collecting one")
    e.add_argument("--data-seed", type=int, default=None, metavar="S",
                   help="one dataset seed only: the same as --data-seeds S")
    e.add_argument("--policy", default=None, metavar="P",
                   help="one data source only: the same as --sources P")
    e.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    e.set_defaults(func=cmd_experiment)

    c = subparsers.add_parser(
        "check-symmetry", help="check a spec's symmetry against the simulator",
        description="Sample states with a random policy, move each by a random group element "
                    "of SPEC, step the simulator from both states (the moved one with the "
                    "transformed controls) and report the commutation error "
                    "|phi_g(step(x, u)) - step(phi_g(x), psi_g(u))| per state component. Exit "
                    "status 0 when every component is within --tol, 1 when some component "
                    "breaks the symmetry (they are marked BROKEN), 2 on bad input.")
    c.add_argument("env", metavar="ENV", help=ENV_HELP)
    c.add_argument("spec", metavar="SPEC",
                   help="the spec (or a generated numpy module) whose action is checked; for "
                        "gym:<ID> also the spec that describes the environment's layout")
    c.add_argument("--env-kwargs", type=_json_object, default=None, metavar="JSON",
                   help="for gym:<ID>: keyword arguments of gymnasium.make, a JSON object")
    c.add_argument("--states", type=_positive_int, default=100, metavar="N",
                   help="states checked, one random group element each (default: 100)")
    c.add_argument("--rollout-steps", type=_positive_int, default=20, metavar="K",
                   help="random-policy steps (at most) from a reset to a sampled state "
                        "(default: 20)")
    c.add_argument("--horizon", type=_positive_int, default=1, metavar="H",
                   help="steps compared from each pair of states (default: 1)")
    c.add_argument("--tol", type=_positive_float, default=1e-6, metavar="TOL",
                   help="largest commutation error accepted (default: 1e-06)")
    c.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default: 0)")
    c.add_argument("--scale", type=_scale_list, default=None, metavar="NAME=S,...",
                   help="sample_group scales of some group parameters instead of the data's "
                        "spread (0 keeps a real parameter at the identity), e.g. goal1_ty=0")
    c.set_defaults(func=cmd_check_symmetry)

    d = subparsers.add_parser(
        "discover", help="find the symmetry of an environment and write it as a spec",
        description="Search the simulator for the symmetry of its dynamics: sample states, "
                    "test candidate actions on the observation (translations, 2 pi shifts, "
                    "rotations of pairs, scalings, and the combinations that commute with the "
                    "step to first order) with finite group elements on the simulator itself, "
                    "keep those whose largest defect is within --tol and that form a group, and "
                    "write a spec (derived and checked with check-symmetry before it is "
                    "written) and a report of every candidate. Exit status 0 when a symmetry "
                    "was found and its spec confirmed, 1 when none was found (or it failed its "
                    "check; the report is written either way), 2 on bad input. "
                    "docs/discover.md walks through it.")
    d.add_argument("env", metavar="ENV",
                   help=f"environment: {', '.join(ENV_DEFAULTS)}, or gym:<ID> (a gymnasium "
                        "MuJoCo environment; its observation must be its qpos and qvel: the "
                        "keyword arguments that make it so are added when it has them)")
    d.add_argument("--env-kwargs", type=_json_object, default=None, metavar="JSON",
                   help="for gym:<ID>: keyword arguments of gymnasium.make, a JSON object")
    d.add_argument("-o", "--out", default=None, metavar="SPEC",
                   help="the spec to write (default: discovered/<env>.yaml); the report goes "
                        "next to it as <stem>.discover.md and <stem>.discover.json")
    d.add_argument("--states", type=_positive_int, default=48, metavar="N",
                   help="sampled states; every candidate is tested on them (default: 48)")
    d.add_argument("--rollout-steps", type=_positive_int, default=20, metavar="K",
                   help="random-policy steps (at most) from a reset to a sampled state "
                        "(default: 20)")
    d.add_argument("--horizon", type=_positive_int, default=2, metavar="H",
                   help="steps compared from each pair of states (default: 2)")
    d.add_argument("--tol", type=_positive_float, default=1e-6, metavar="TOL",
                   help="largest defect a kept candidate may have (default: 1e-06)")
    d.add_argument("--max-scale", type=_positive_float, default=1000.0, metavar="X",
                   help="translations are tested up to X times the data's spread (default: 1000)")
    d.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default: 0)")
    d.add_argument("--no-check", action="store_true",
                   help="write the spec without deriving it and checking it with check-symmetry")
    d.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=cmd_discover)


def _env_options(args) -> dict:
    if args.env.startswith(GYM_PREFIX):
        kwargs = check_env_kwargs(args.env[len(GYM_PREFIX):], args.env_kwargs or {})
        return {"spec": args.spec, "env_kwargs": kwargs}
    if args.spec or args.env_kwargs:
        raise CartanError(f"cartan: --spec and --env-kwargs are for gym:<ID> environments; "
                          f"{args.env} has its own state")
    return {}


def cmd_check_symmetry(args) -> int:
    """``cartan check-symmetry``: 0 when the symmetry holds within --tol, 1 when it breaks."""
    from cartan import load_frame
    from cartan.harness.environments import make_env
    from cartan.harness.symmetry import check_symmetry

    _check_env(args.env)
    if args.env.startswith(GYM_PREFIX):
        check_env_kwargs(args.env[len(GYM_PREFIX):], args.env_kwargs or {})
    frame = load_frame(args.spec, "numpy")
    if args.env.startswith(GYM_PREFIX):
        adapter = make_env(args.env, spec=args.spec, env_kwargs=args.env_kwargs or {})
    elif args.env_kwargs:
        raise CartanError(f"cartan: --env-kwargs is for gym:<ID> environments; {args.env} has "
                          f"its own configuration")
    else:
        adapter = make_env(args.env)
    try:
        report = check_symmetry(adapter, frame, states=args.states,
                                rollout_steps=args.rollout_steps, horizon=args.horizon,
                                seed=args.seed, tol=args.tol, spec=args.spec, scale=args.scale)
    finally:
        adapter.close()
    print(report.format())
    return 0 if report.passed else 1


def _check_env(name: str) -> None:
    from cartan.harness.config import check_env_name

    try:
        check_env_name(name)
    except ValueError as exc:
        raise CartanError(f"cartan: {exc}") from None


def _default_policy(env: str) -> str:
    from cartan.harness.config import env_defaults

    return env_defaults(env).policy


def cmd_collect(args) -> int:
    """``cartan collect``; SIGTERM at any point (cartan.files.Staged's handler) stops the
    workers, writes nothing and exits 143 with one line."""
    from cartan import files

    with files.Staged():
        return _collect(args)


def _collect(args) -> int:
    from cartan.harness import data, policies

    _check_env(args.env)
    policy = args.policy or _default_policy(args.env)
    if policy not in policies.policy_names():
        raise CartanError(f"cartan: unknown policy {policy!r}; valid: "
                          f"{', '.join(policies.policy_names())}")
    options = _env_options(args)
    out = args.out or (f"data/{args.env.replace(':', '_')}_{policy}_{args.transitions}"
                       f"_seed{args.seed}.npz")
    try:
        path = data.collect(args.env, args.transitions, policy, args.seed, out,
                            progress=not args.quiet, workers=args.workers, env_options=options)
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


# ExperimentConfig settings the command line sets (argparse dest = field name; None = default)
CONFIG_ARGUMENTS = ("seeds", "depths", "width", "updates", "eval_every", "batch_size", "lr",
                    "weight_decay", "fractions", "efficiency_depths", "transitions",
                    "data_seeds", "sources", "arms", "patience", "min_improvement",
                    "flush_denormals")


def experiment_config(args):
    """The one ExperimentConfig the parsed ``cartan experiment`` arguments describe."""
    import os

    from cartan.harness.config import RunOptions, default_out_dir

    _check_env(args.env)
    _env_options(args)
    given = {name: getattr(args, name) for name in CONFIG_ARGUMENTS}
    if args.policy is not None:
        if args.sources is not None:
            raise CartanError("cartan: --policy P is --sources P; give one of them")
        given["sources"] = (args.policy,)
    if args.data_seed is not None:
        if args.data_seeds is not None:
            raise CartanError("cartan: --data-seed S is --data-seeds S; give one of them")
        given["data_seeds"] = (args.data_seed,)
    if given["sources"] is not None:
        from cartan.harness.policies import policy_names

        unknown = [s for s in given["sources"] if s not in policy_names()]
        if unknown:
            raise CartanError(f"cartan: unknown data source {unknown[0]!r}; valid: "
                              f"{', '.join(policy_names())}")
    dataset = getattr(args, "dataset_meta", None)
    if dataset is not None:  # --dataset: that dataset alone
        given.update(sources=(dataset["policy"],), data_seeds=(dataset["seed"],))
    try:
        config = ExperimentConfig.for_env(
            args.env, quick=args.quick, spec=args.spec, env_kwargs=args.env_kwargs, **given)
    except ValueError as exc:
        raise CartanError(f"cartan: {exc}") from None
    workers = args.workers or (1 if args.quick else min(2, os.cpu_count() or 1))
    if args.address is not None and args.executor != "ray":
        raise CartanError("cartan: --address is for --executor ray")
    options = RunOptions(
        out_dir=args.out or default_out_dir(args.env, args.quick),
        data_dir=args.data_dir, dataset=args.dataset, workers=workers,
        executor=args.executor, address=args.address,
        progress=not args.quiet, command=_command_line(args))
    return config, options


def cmd_experiment(args) -> int:
    """``cartan experiment``; SIGTERM at any point as for ``collect`` (exit 143, no output)."""
    from cartan import files

    with files.Staged():
        return _experiment(args)


def _experiment(args) -> int:
    from cartan.harness import data, experiment

    _check_env(args.env)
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
        if args.sources or args.data_seeds or args.policy or args.data_seed is not None:
            raise CartanError("cartan: --dataset FILE is the only dataset; it takes no "
                              "--sources, --policy, --data-seeds or --data-seed")
        args.dataset_meta = ds.meta
    config, options = experiment_config(args)
    try:
        summary = experiment.run_experiment(config, options)
    except data.DataError as exc:
        raise CartanError(f"cartan: cannot read dataset: {exc}") from None
    except (FileNotFoundError, ValueError) as exc:
        raise CartanError(f"cartan: {exc}") from None
    out = Path(summary["out_dir"])
    if not args.quiet:
        print((out / "results.md").read_text().split("## Open-loop")[0].rstrip())
    print(f"wrote {out}/results.md, CSVs (runs, convergence, rollout, per_component, "
          "equivariance, datasets, sources, data_efficiency), plots, summary.json, models/",
          file=sys.stdout)
    return 0


def cmd_discover(args) -> int:
    """``cartan discover``: 0 with a confirmed spec written, 1 when no symmetry was found or its
    spec failed its check (the report is written either way); SIGTERM as for ``collect``."""
    from cartan import files

    with files.Staged() as staged:
        return _discover(args, staged)


def _discover(args, staged) -> int:
    import shlex
    import tempfile

    from cartan import files
    from cartan.harness import discover_report
    from cartan.harness.discover import Settings, discover, make_adapter, spec_text

    _check_env(args.env)
    stem = files.module_stem(args.env.removeprefix(GYM_PREFIX).replace("-", "_").lower())
    spec_path = Path(args.out) if args.out else Path("discovered") / f"{stem}.yaml"
    if spec_path.suffix.lower() not in (".yaml", ".yml"):
        raise CartanError(f"cartan: -o {spec_path}: a spec's file name ends in .yaml")
    base = spec_path.with_suffix("")
    md_path, json_path = Path(f"{base}.discover.md"), Path(f"{base}.discover.json")
    for target in (spec_path, md_path, json_path):
        files.check_target(target)
    argv = getattr(args, "argv", None)
    command = "cartan " + shlex.join(argv) if argv else f"cartan discover {args.env}"
    if args.env.startswith(GYM_PREFIX):
        check_env_kwargs(args.env[len(GYM_PREFIX):], args.env_kwargs or {})
    adapter = make_adapter(args.env, args.env_kwargs)
    if getattr(adapter, "added_kwargs", None):
        import json

        print(f"note: {adapter.env_id} observes its qpos and qvel with "
              f"{json.dumps(adapter.added_kwargs)}; using them (pass them as --env-kwargs to "
              f"check-symmetry, collect and experiment too)")
    settings = Settings(states=args.states, rollout_steps=args.rollout_steps,
                        horizon=args.horizon, tol=args.tol, seed=args.seed,
                        max_scale=args.max_scale)
    log = (lambda text: None) if args.quiet else (lambda text: print(text, flush=True))
    try:
        found = discover(adapter, settings, progress=not args.quiet, log=log)
        verification, text = None, None
        if found.found:
            text = spec_text(found, files.module_stem(spec_path.stem), command)
            if not args.no_check:
                with tempfile.TemporaryDirectory() as tmp:
                    trial = Path(tmp) / spec_path.name
                    trial.write_text(text)
                    verification = _verify(adapter, trial, settings)
    finally:
        adapter.close()
    ok = found.found and (verification is None or (verification.derived and verification.check_passed))
    written_spec = str(spec_path) if ok else None
    staged.add(md_path, discover_report.markdown(found, command, written_spec, verification))
    staged.add(json_path, discover_report.as_json(found, command, written_spec, verification))
    if ok:
        staged.add(spec_path, text)
    for line in discover_report.summary_lines(found, verification):
        print(line)
    if ok:
        kwargs = ""
        if found.env_kwargs:
            import json

            kwargs = " --env-kwargs " + shlex.quote(json.dumps(found.env_kwargs, sort_keys=True))
        print(f"wrote {spec_path}, {md_path}, {json_path}")
        print("next: cartan derive " + shlex.quote(str(spec_path)) + " --report")
        print(f"      cartan check-symmetry {args.env} {shlex.quote(str(spec_path))}{kwargs}")
        quick = ""
        if args.env.startswith(GYM_PREFIX):  # short episodes, so that --quick's 1,000
            import json  # transitions hold several (an episode split needs two at least)

            quick = (f" --spec {shlex.quote(str(spec_path))} --env-kwargs "
                     + shlex.quote(json.dumps({**found.env_kwargs, "max_episode_steps": 100},
                                              sort_keys=True)))
        print(f"      cartan experiment {args.env}{quick} --quick")
        return 0
    print(f"wrote {md_path}, {json_path} (no spec: "
          f"{'no symmetry found' if not found.found else 'the spec failed its check'})")
    return 1


def _verify(adapter, spec, settings):
    """Derive ``spec`` and check it against ``adapter``'s simulator (check-symmetry's defaults)."""
    import time

    from cartan import load_frame
    from cartan.errors import SpecError
    from cartan.harness.discover_report import Verification
    from cartan.harness.symmetry import check_symmetry

    start = time.perf_counter()
    try:
        frame = load_frame(spec, "numpy")
    except SpecError as exc:
        return Verification(False, message=" ".join(exc.render().split())[:400])
    seconds = time.perf_counter() - start
    report = check_symmetry(adapter, frame, states=min(100, 2 * settings.states),
                            horizon=settings.horizon, seed=settings.seed + 1, tol=settings.tol,
                            spec=str(spec))
    import numpy as np

    worst = float(np.max(np.maximum(report.max_error, report.max_residual))) if report.pairs else float("nan")
    return Verification(True, seconds, report.passed, worst, report.pairs,
                        report.format().splitlines()[-1])
