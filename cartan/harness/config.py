"""The configuration layer of the harness: every hyper-parameter of an experiment, once.

* :class:`TrainConfig`: one training run's settings (updates, batch size, lr, weight decay,
  evaluation cadence), the single place their defaults live;
* :class:`ExperimentConfig`: an experiment's grid (arms and their frames, width, depths,
  seeds), its ``TrainConfig``, the data-efficiency fractions, the dataset (size, policy, seed,
  environment options), the split and the equivariance probe. ``ExperimentConfig.for_env``
  builds one from ``ENV_DEFAULTS`` (or ``GYM_DEFAULTS`` for ``gym:<ID>``), ``QUICK`` and
  explicit overrides; ``as_dict()`` is what ``summary.json`` records;
* :class:`RunSpec`: one run of the grid, with its stable per-stream seeds;
* :class:`RunOptions`: where and how an experiment runs (folders, workers, progress), none of
  which changes a number.

Only the standard library is imported here, so the command line can show these defaults in
its ``--help`` without loading torch or the simulators.
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["GYM_PREFIX", "TrainConfig", "EnvDefaults", "ENV_DEFAULTS", "GYM_DEFAULTS", "QUICK",
           "env_names", "check_env_name", "env_defaults", "RunSpec", "ExperimentConfig",
           "RunOptions", "default_out_dir"]

GYM_PREFIX = "gym:"  # gym:<ID>: any registered gymnasium environment, described by a spec


@dataclass(frozen=True)
class TrainConfig:
    """The hyper-parameters of one training run (the single place their defaults live)."""

    updates: int = 20_000  # Adam parameter updates
    batch_size: int = 256  # minibatch size (capped at the training-set size)
    lr: float = 3e-4  # Adam learning rate
    weight_decay: float = 1e-4  # Adam's L2 weight decay
    eval_every: int = 500  # updates between evaluations of the test observation error

    def __post_init__(self) -> None:
        for name in ("updates", "batch_size", "eval_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ValueError(f"need lr > 0 and weight_decay >= 0, got {self.lr}, {self.weight_decay}")



@dataclass(frozen=True)
class EnvDefaults:
    """Per-environment defaults (the paper's widths; data sizes fitted to the budget)."""

    frames: dict  # arm -> frame: anything cartan.load_frame takes (relative files: see _frame)
    width: int
    policy: str = "goal"
    transitions: int = 60_000
    collect_workers: int = 1  # processes for data collection (parking's simulator is slow)


ENV_DEFAULTS: dict[str, EnvDefaults] = {
    "parking": EnvDefaults({"symmetric": "generated/parking_torch.py",
                            "joint": "generated/parking_joint_torch.py"},
                           width=128, transitions=50_000, collect_workers=2),
    "reacher": EnvDefaults({"symmetric": "generated/reacher_torch.py"}, width=64,
                           transitions=100_000),
    "reacher_v5": EnvDefaults({"symmetric": "generated/reacher_v5_torch.py"}, width=64,
                              transitions=100_000),
    "ant": EnvDefaults({"symmetric": "generated/ant_torch.py"}, width=128, policy="random",
                       transitions=100_000),
}

# gym:<ID> with a spec: the symmetric arm's frame is the spec (filled in by for_env).
GYM_DEFAULTS = EnvDefaults({}, width=128, policy="random", transitions=100_000)

# --quick: a tiny version of the whole pipeline (for tests), well under a minute.
QUICK = {"transitions": 2_000, "updates": 200, "eval_every": 50, "seeds": 2,
         "depths": (1, 2), "fractions": (0.1, 1.0)}


def env_names() -> tuple[str, ...]:
    return tuple(ENV_DEFAULTS)


def check_env_name(name: str) -> None:
    """Raise ``ValueError`` unless ``name`` is a shipped environment or ``gym:<ID>``."""
    if name not in ENV_DEFAULTS and not (name.startswith(GYM_PREFIX) and len(name) > len(GYM_PREFIX)):
        raise ValueError(f"unknown environment {name!r}; valid environments: "
                         f"{', '.join(ENV_DEFAULTS)}, or {GYM_PREFIX}<ID> with a spec for any "
                         f"gymnasium environment")


def env_defaults(env: str) -> EnvDefaults:
    """The defaults of ``env`` (``GYM_DEFAULTS`` for ``gym:<ID>``); ``ValueError`` if unknown."""
    check_env_name(env)
    return GYM_DEFAULTS if env.startswith(GYM_PREFIX) else ENV_DEFAULTS[env]


@dataclass(frozen=True)
class RunSpec:
    """One training run of the grid."""

    arm: str
    frame: str | None  # the arm's frame reference; None for the baseline
    depth: int
    width: int
    seed: int
    fraction: float = 1.0
    activation: str = "silu"
    train: TrainConfig = TrainConfig()

    @property
    def label(self) -> str:
        frac = "" if self.fraction >= 1.0 else f" {self.fraction:.0%}"
        return f"{self.arm} d{self.depth} s{self.seed}{frac}"

    @property
    def file_stem(self) -> str:
        """``symmetric_d2_s0`` (``..._f0.1`` for a data-efficiency run): its weights' file."""
        frac = "" if self.fraction >= 1.0 else f"_f{self.fraction:g}"
        return f"{self.arm}_d{self.depth}_s{self.seed}{frac}"

    def subseed(self, what: str) -> int:
        """A stable 32-bit seed for one random stream of this run (crc32, not hash())."""
        key = f"{what}|{self.arm}|{self.depth}|{self.width}|{self.fraction}|{self.seed}"
        return zlib.crc32(key.encode())


@dataclass(frozen=True)
class ExperimentConfig:
    """Every hyper-parameter of one experiment; build it with :meth:`for_env`."""

    env: str
    frames: dict  # arm -> frame reference, for every symmetric arm (and the equivariance table)
    arms: tuple[str, ...]
    width: int
    depths: tuple[int, ...] = (1, 2, 3)
    seeds: int = 4
    activation: str = "silu"
    train: TrainConfig = TrainConfig()
    fractions: tuple[float, ...] = (0.01, 0.1, 1.0)  # data-efficiency sweep; () skips it
    efficiency_depths: tuple[int, ...] = (1,)  # depths of the sweep (a subset of depths)
    transitions: int = 60_000  # dataset size
    policy: str = "goal"  # behaviour policy of the dataset
    data_seed: int = 0  # collection seed of the dataset
    env_options: dict = field(default_factory=dict)  # adapter options (spec, env_kwargs)
    test_fraction: float = 0.2  # episodes held out for the test split
    split_seed: int = 0
    equiv_states: int = 256  # test states probed for equivariance
    equiv_groups: int = 4  # random group elements per probed state
    equiv_seed: int = 12345
    quick: bool = False

    def __post_init__(self) -> None:
        unknown = [a for a in self.arms if a != "baseline" and a not in self.frames]
        if unknown:
            raise ValueError(f"arms {', '.join(unknown)} have no frame; arms: baseline, "
                             f"{', '.join(self.frames)}")
        if self.seeds < 1 or self.width < 1 or not self.depths or min(self.depths) < 1:
            raise ValueError("seeds, width and depths must be positive")
        if any(not 0.0 < f <= 1.0 for f in self.fractions):
            raise ValueError(f"fractions must lie in (0, 1], got {list(self.fractions)}")

    @classmethod
    def for_env(cls, env: str, quick: bool = False, spec: str | None = None,
                env_kwargs: dict | None = None, **overrides) -> "ExperimentConfig":
        """The configuration of ``env``: its defaults, ``QUICK`` sizes when ``quick``, then the
        ``overrides`` (fields of this class or of ``TrainConfig``; ``None`` means default).

        ``gym:<ID>`` needs ``spec`` (its symmetric arm's frame) and takes ``env_kwargs``."""
        d = env_defaults(env)
        frames, env_options = dict(d.frames), {}
        if env.startswith(GYM_PREFIX):
            if not spec:
                raise ValueError(f"environment {env} needs a spec (--spec SPEC)")
            frames = {"symmetric": str(spec)}
            env_options = {"spec": str(spec), "env_kwargs": dict(env_kwargs or {})}
        elif spec or env_kwargs:
            raise ValueError(f"--spec and --env-kwargs are for gym:<ID> environments; "
                             f"{env} has its own")
        given = {**(QUICK if quick else {}),
                 **{k: v for k, v in overrides.items() if v is not None}}
        train_keys = {f.name for f in dataclasses.fields(TrainConfig)}
        own_keys = {f.name for f in dataclasses.fields(cls)} - {"train", "env", "quick"}
        unknown = set(given) - train_keys - own_keys
        if unknown:
            raise TypeError(f"unknown experiment settings: {', '.join(sorted(unknown))}")
        train = {k: v for k, v in given.items() if k in train_keys}
        if "eval_every" not in train:  # about 20 evaluations for short runs
            updates = train.get("updates", TrainConfig.updates)
            train["eval_every"] = min(TrainConfig.eval_every, max(1, updates // 20))
        own = {k: v for k, v in given.items() if k in own_keys}
        own.setdefault("frames", frames)
        own.setdefault("arms", ("baseline",) + tuple(own["frames"]))
        depths = tuple(own.get("depths", cls.depths))
        fractions = tuple(own.get("fractions", cls.fractions))
        eff = tuple(own.get("efficiency_depths", cls.efficiency_depths))
        own.update(depths=depths, fractions=fractions, arms=tuple(own["arms"]),
                   efficiency_depths=tuple(x for x in eff if x in depths) if fractions else ())
        return cls(env=env, quick=quick, train=TrainConfig(**train),
                   **{"width": d.width, "policy": d.policy, "transitions": d.transitions,
                      "env_options": env_options, **own})

    def runs(self) -> list[RunSpec]:
        """The main grid (arms x depths x seeds), then the data-efficiency runs below 100%."""
        base = dict(width=self.width, activation=self.activation, train=self.train)
        specs = [RunSpec(arm, self.frames.get(arm), d, seed=s, **base)
                 for d in self.depths for arm in self.arms for s in range(self.seeds)]
        specs += [RunSpec(arm, self.frames.get(arm), d, seed=s, fraction=f, **base)
                  for f in self.fractions if f < 1.0 for d in self.efficiency_depths
                  for arm in self.arms for s in range(self.seeds)]
        return specs

    def as_dict(self) -> dict:
        """JSON-ready: every field, tuples as lists."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


@dataclass(frozen=True)
class RunOptions:
    """Where and how an experiment runs; none of it changes a number of the results."""

    out_dir: str | Path
    data_dir: str | Path = "data"  # dataset cache
    dataset: str | None = None  # use this .npz instead of the cache
    workers: int = 1  # training processes (the results do not depend on it)
    progress: bool = True
    command: str | None = None  # recorded in the reports


def default_out_dir(env: str, quick: bool) -> Path:
    """``docs/results/<env>/`` for a shipped environment's full run; ``runs/<env>[-quick]/``
    (an ignored folder) for quick runs and gym environments."""
    if env in ENV_DEFAULTS and not quick:
        return Path("docs/results") / env
    return Path("runs") / (env.replace(":", "_") + ("-quick" if quick else ""))
