"""The configuration layer of the harness: every hyper-parameter of an experiment, once.

* :class:`TrainConfig`: one training run's settings (the cap on updates, batch size, lr,
  weight decay, validation cadence and the early-stopping criterion), the single place their
  defaults live;
* :data:`ARMS`: what each arm of the grid is (its model, the frame it uses, whether it is
  trained on augmented minibatches), built from the spec alone for any frame;
* :class:`ExperimentConfig`: an experiment's grid (arms and their frames, width, depths,
  seeds), its ``TrainConfig``, the data sources and dataset seeds, the data-efficiency
  fractions, the dataset size and environment options, the three-way split, the metrics'
  settings. ``ExperimentConfig.for_env`` builds one from the environment's defaults (its
  module in :mod:`cartan.harness.environments`; ``ENV_DEFAULTS`` and ``GYM_DEFAULTS`` here),
  ``QUICK`` and explicit overrides; ``as_dict()`` is what ``summary.json`` records;
* :class:`RunSpec`: one run of the grid, with its stable per-stream seeds;
* :class:`RunOptions`: where and how an experiment runs (folders, workers, executor,
  progress), none of which changes a number.

The grid (``ExperimentConfig.runs``) has three parts, all on the same split of each dataset:

1. the **main grid**: every arm x depth x initialisation seed on the main dataset (the first
   source, the first dataset seed);
2. the **data sweep**: ``sweep_arms`` x ``sweep_depths`` x seeds on every other (source,
   dataset seed) pair, so each source has at least two datasets and error bars cover data and
   initialisation seeds;
3. the **data-efficiency sweep**: ``efficiency_arms`` x ``efficiency_depths`` x seeds on
   fractions below 1 of the main dataset's training split (100% is the main grid's run).

Only the standard library and the environment registry (:mod:`cartan.harness.environments`,
whose modules import numpy but no simulator or torch until used) are imported here, so the
command line can show these defaults in its ``--help`` without loading torch or the simulators.
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from cartan.harness import environments
from cartan.harness.environments import GYM_PREFIX, EnvDefaults

__all__ = ["GYM_PREFIX", "TrainConfig", "ArmDef", "ARMS", "EnvDefaults", "ENV_DEFAULTS",
           "GYM_DEFAULTS", "QUICK", "env_names", "check_env_name", "env_defaults", "RunSpec",
           "ExperimentConfig", "RunOptions", "default_out_dir"]

@dataclass(frozen=True)
class TrainConfig:
    """The hyper-parameters of one training run (the single place their defaults live).

    Early stopping (on the validation split only): after every evaluation, a run whose
    validation error has not improved by more than ``min_improvement`` (relative) on the best
    error so far for ``patience`` consecutive evaluations stops; ``updates`` caps the run.
    A run that reaches the cap without stopping is *budget-bound*. The checkpoint kept is the
    one with the lowest validation error."""

    updates: int = 20_000  # cap on Adam parameter updates (per environment: ENV_DEFAULTS)
    batch_size: int = 256  # minibatch size (per member for ensembles; capped at the train size)
    lr: float = 3e-4  # Adam learning rate
    weight_decay: float = 1e-4  # Adam's L2 weight decay
    eval_every: int = 500  # updates between evaluations of the validation error
    patience: int = 5  # evaluations without a relative improvement > min_improvement
    min_improvement: float = 0.01  # relative improvement over the best that resets patience
    # float32 subnormals flushed to zero while training (CPU FTZ/DAZ): about 2x faster updates
    # late in long runs whose inputs include constants (benchmarks/denormals.py); off by
    # default, because it can change results in the last bits and the committed runs are IEEE
    flush_denormals: bool = False

    def __post_init__(self) -> None:
        for name in ("updates", "batch_size", "eval_every", "patience"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ValueError(f"need lr > 0 and weight_decay >= 0, got {self.lr}, {self.weight_decay}")
        if not 0.0 <= self.min_improvement < 1.0:
            raise ValueError(f"min_improvement must lie in [0, 1), got {self.min_improvement}")


@dataclass(frozen=True)
class ArmDef:
    """One arm: its model (``plain``: MLP on (x, u); ``equivariant``: the paper's Delta F on a
    frame; ``ensemble`` / ``equivariant_ensemble``: probabilistic ensembles of the two forms,
    Gaussian NLL), the frame it uses (a key of ``ExperimentConfig.frames``) and whether its
    minibatches are moved by random group elements of that frame (augmentation)."""

    model: str
    frame: str | None = None
    augment: bool = False

    @property
    def ensemble(self) -> bool:
        return self.model in ("ensemble", "equivariant_ensemble")


ARMS: dict[str, ArmDef] = {
    "baseline": ArmDef("plain"),
    "symmetric": ArmDef("equivariant", "symmetric"),
    "augmented": ArmDef("plain", "symmetric", augment=True),
    "ensemble": ArmDef("ensemble"),
    "ensemble_symmetric": ArmDef("equivariant_ensemble", "symmetric"),
    "joint": ArmDef("equivariant", "joint"),  # parking: one SE(2) for the whole scene
}
DEFAULT_ARMS = ("baseline", "symmetric", "augmented", "ensemble", "ensemble_symmetric")


# The environments' defaults live in their modules (cartan.harness.environments, one module per
# environment); these names are the registry's. Sized from measured costs (one core, these
# widths, incl. validation): about 0.9 ms per update for a deterministic model at width 64
# (reacher), 1.1-2.5 ms at width 128 (parking, ant), 2x that for the augmented arm and 1.5-2x
# for the ensembles; the caps keep each default run near 10-15 minutes on two free cores
# (docs/results.md gives the full protocol's command).
ENV_DEFAULTS: dict[str, EnvDefaults] = {name: environments.env_defaults(name)
                                        for name in environments.names()}

# gym:<ID> with a spec: the symmetric arm's frame is the spec (filled in by for_env).
GYM_DEFAULTS = environments.env_defaults(GYM_PREFIX + "<ID>")

# --quick: a tiny version of the whole pipeline (for tests), well under a minute.
QUICK = {"transitions": 1_000, "updates": 200, "eval_every": 50, "patience": 3, "seeds": 2,
         "depths": (1, 2), "data_seeds": (0,), "fractions": (0.25, 1.0),
         "rollout_horizons": (5, 10), "equiv_states": 64}


def env_names() -> tuple[str, ...]:
    return tuple(ENV_DEFAULTS)


def check_env_name(name: str) -> None:
    """Raise ``ValueError`` unless ``name`` is a shipped environment or ``gym:<ID>``."""
    environments.check_env_name(name)


def env_defaults(env: str) -> EnvDefaults:
    """The defaults of ``env`` (``GYM_DEFAULTS`` for ``gym:<ID>``); ``ValueError`` if unknown."""
    return environments.env_defaults(env)


@dataclass(frozen=True)
class RunSpec:
    """One training run of the grid."""

    arm: str
    model: str  # ArmDef.model
    frame: str | None  # the frame reference the model (or its augmentation) uses
    depth: int
    width: int
    seed: int
    fraction: float = 1.0
    activation: str = "silu"
    train: TrainConfig = TrainConfig()
    source: str = "goal"  # behaviour policy of the dataset
    data_seed: int = 0  # collection seed of the dataset
    main_data: bool = True  # the main dataset (file names and seeds without source/seed)
    augment: bool = False
    members: int = 1  # ensemble members (1: a deterministic model)

    @property
    def label(self) -> str:
        frac = "" if self.fraction >= 1.0 else f" {self.fraction:.0%}"
        data = "" if self.main_data else f" {self.source}/{self.data_seed}"
        return f"{self.arm} d{self.depth} s{self.seed}{frac}{data}"

    @property
    def file_stem(self) -> str:
        """``symmetric_d2_s0`` (``..._f0.1`` for a data-efficiency run,
        ``..._random_data1`` for a run on another dataset than the main one)."""
        frac = "" if self.fraction >= 1.0 else f"_f{self.fraction:g}"
        data = "" if self.main_data else f"_{self.source}_data{self.data_seed}"
        return f"{self.arm}_d{self.depth}_s{self.seed}{frac}{data}"

    def subseed(self, what: str) -> int:
        """A stable 32-bit seed for one random stream of this run (crc32, not hash())."""
        key = f"{what}|{self.arm}|{self.depth}|{self.width}|{self.fraction}|{self.seed}"
        if not self.main_data:
            key += f"|{self.source}|{self.data_seed}"
        return zlib.crc32(key.encode())


@dataclass(frozen=True)
class ExperimentConfig:
    """Every hyper-parameter of one experiment; build it with :meth:`for_env`."""

    env: str
    frames: dict  # group name -> frame reference (the arms' frames, the equivariance table)
    arms: tuple[str, ...]
    width: int
    depths: tuple[int, ...] = (1, 2, 3)
    seeds: int = 2  # initialisation seeds per configuration
    activation: str = "silu"  # deterministic arms (the ensembles use ensemble_activation)
    ensemble_activation: str = "relu"  # the paper's d3rlpy ensembles
    members: int = 3
    ensemble_batch_size: int = 100  # the paper's batch size (per member)
    train: TrainConfig = TrainConfig()
    sources: tuple[str, ...] = ("goal", "random")  # the first is the main dataset's
    data_seeds: tuple[int, ...] = (0, 1)  # the first is the main dataset's
    sweep_arms: tuple[str, ...] = ("baseline", "symmetric", "augmented")
    sweep_depths: tuple[int, ...] = (1,)
    fractions: tuple[float, ...] = (0.01, 0.1, 1.0)  # data-efficiency sweep; () skips it
    efficiency_depths: tuple[int, ...] = (1,)  # depths of the sweep (a subset of depths)
    efficiency_arms: tuple[str, ...] = ("baseline", "symmetric")
    transitions: int = 60_000  # size of each dataset (but those in source_transitions)
    source_transitions: dict = field(default_factory=dict)  # source -> its datasets' size
    env_options: dict = field(default_factory=dict)  # adapter options (spec, env_kwargs)
    val_fraction: float = 0.1  # episodes held out for validation (selection, early stopping)
    test_fraction: float = 0.2  # episodes held out for the test split (measured once)
    split_seed: int = 0
    rollout_horizons: tuple[int, ...] = (5, 10, 25)
    equiv_states: int = 256  # test states probed for equivariance
    equiv_groups: int = 4  # random group elements per probed state
    equiv_seed: int = 12345
    quick: bool = False

    def __post_init__(self) -> None:
        unknown = [a for a in self.arms if a not in ARMS]
        if unknown:
            raise ValueError(f"unknown arms {', '.join(unknown)}; valid arms: {', '.join(ARMS)}")
        frameless = [a for a in self.arms if ARMS[a].frame and ARMS[a].frame not in self.frames]
        if frameless:
            raise ValueError(f"arms {', '.join(frameless)} need a frame this environment does "
                             f"not have; its frames: {', '.join(self.frames) or 'none'}")
        if self.seeds < 1 or self.width < 1 or not self.depths or min(self.depths) < 1:
            raise ValueError("seeds, width and depths must be positive")
        if any(not 0.0 < f <= 1.0 for f in self.fractions):
            raise ValueError(f"fractions must lie in (0, 1], got {list(self.fractions)}")
        if not self.sources or not self.data_seeds:
            raise ValueError("need at least one data source and one dataset seed")
        if not (0 < self.val_fraction and 0 < self.test_fraction
                and self.val_fraction + self.test_fraction < 1):
            raise ValueError(f"need val_fraction, test_fraction > 0 with a sum below 1, got "
                             f"{self.val_fraction}, {self.test_fraction}")
        if not self.rollout_horizons or min(self.rollout_horizons) < 1:
            raise ValueError("rollout horizons must be positive integers")

    @classmethod
    def for_env(cls, env: str, quick: bool = False, spec: str | None = None,
                env_kwargs: dict | None = None, **overrides) -> "ExperimentConfig":
        """The configuration of ``env``: its defaults, ``QUICK`` sizes when ``quick``, then the
        ``overrides`` (fields of this class or of ``TrainConfig``; ``None`` means default).

        ``gym:<ID>`` needs ``spec`` (the frame of its symmetric arms) and takes ``env_kwargs``."""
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
        train.setdefault("updates", d.updates)
        if "eval_every" not in train:  # about 20 evaluations for short runs
            train["eval_every"] = min(TrainConfig.eval_every, max(1, train["updates"] // 20))
        own = {k: v for k, v in given.items() if k in own_keys}
        own.setdefault("frames", frames)
        arms = tuple(own.get("arms") or (DEFAULT_ARMS + (("joint",) if "joint" in own["frames"]
                                                          else ())))
        own["arms"] = arms
        for key in ("sweep_arms", "efficiency_arms"):
            own[key] = tuple(a for a in own.get(key, getattr(d, key, None) or
                                               getattr(cls, key)) if a in own["arms"])
        depths = tuple(own.get("depths", cls.depths))
        fractions = tuple(own.get("fractions", cls.fractions))
        own.update(depths=depths, fractions=fractions)
        for key in ("efficiency_depths", "sweep_depths"):
            own[key] = tuple(x for x in own.get(key, getattr(cls, key)) if x in depths)
        if not fractions:
            own["efficiency_depths"] = ()
        for key in ("sources", "data_seeds", "rollout_horizons"):
            if key in own:
                own[key] = tuple(own[key])
        own.setdefault("sources", d.sources[:2] if quick else d.sources)  # quick: no sac
        if "source_transitions" not in own:  # quick runs and an explicit size: one size
            own["source_transitions"] = ({} if quick or "transitions" in given
                                         else dict(d.source_transitions))
        return cls(env=env, quick=quick, train=TrainConfig(**train),
                   **{"width": d.width, "transitions": d.transitions,
                      "env_options": env_options, **own})

    def transitions_of(self, source: str) -> int:
        """The size of the datasets of ``source``."""
        return int(self.source_transitions.get(source, self.transitions))

    @property
    def main_source(self) -> str:
        return self.sources[0]

    @property
    def datasets(self) -> tuple[tuple[str, int], ...]:
        """Every (source, dataset seed) pair; the first is the main dataset."""
        return tuple((s, k) for s in self.sources for k in self.data_seeds)

    def run_spec(self, arm: str, depth: int, seed: int, fraction: float = 1.0,
                 source: str | None = None, data_seed: int | None = None) -> RunSpec:
        a = ARMS[arm]
        source = self.main_source if source is None else source
        data_seed = self.data_seeds[0] if data_seed is None else data_seed
        train = self.train
        if a.ensemble:
            train = dataclasses.replace(train, batch_size=self.ensemble_batch_size)
        return RunSpec(arm, a.model, self.frames.get(a.frame) if a.frame else None, depth,
                       self.width, seed, fraction=fraction,
                       activation=self.ensemble_activation if a.ensemble else self.activation,
                       train=train, source=source, data_seed=data_seed,
                       main_data=(source, data_seed) == self.datasets[0], augment=a.augment,
                       members=self.members if a.ensemble else 1)

    def runs(self) -> list[RunSpec]:
        """The main grid (depths x arms x seeds), the data sweep on the other datasets, then
        the data-efficiency runs below 100%."""
        specs = [self.run_spec(arm, d, s) for d in self.depths for arm in self.arms
                 for s in range(self.seeds)]
        specs += [self.run_spec(arm, d, s, source=src, data_seed=k)
                  for src, k in self.datasets[1:] for d in self.sweep_depths
                  for arm in self.sweep_arms for s in range(self.seeds)]
        specs += [self.run_spec(arm, d, s, fraction=f)
                  for f in self.fractions if f < 1.0 for d in self.efficiency_depths
                  for arm in self.efficiency_arms for s in range(self.seeds)]
        return specs

    def as_dict(self) -> dict:
        """JSON-ready: every field, tuples as lists."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


@dataclass(frozen=True)
class RunOptions:
    """Where and how an experiment runs; none of it changes a number of the results."""

    out_dir: str | Path
    data_dir: str | Path = "data"  # dataset cache
    dataset: str | None = None  # use this .npz as the main dataset instead of the cache
    workers: int = 1  # training processes (the results do not depend on it)
    executor: str = "local"  # "local" (processes on this machine) or "ray"
    address: str | None = None  # an existing Ray cluster (None: ray.init() locally)
    progress: bool = True
    command: str | None = None  # recorded in the reports


def default_out_dir(env: str, quick: bool) -> Path:
    """``docs/results/<env>/`` for a shipped environment's full run; ``runs/<env>[-quick]/``
    (an ignored folder) for quick runs and gym environments."""
    if env in ENV_DEFAULTS and not quick:
        return Path("docs/results") / env
    return Path("runs") / (env.replace(":", "_") + ("-quick" if quick else ""))
