"""The environment registry: one entry per environment, found by name.

Modelled on gymnasium's registry (``gymnasium.register(id, entry_point, ...)`` then
``gymnasium.make(id)``): every environment module of this package calls :func:`register` once
per environment it defines, with everything cartan knows about it, and every command looks it
up here by name (:func:`get`). A module is imported the first time the registry is asked
anything (:func:`_discover`: every module of the package whose name does not start with ``_``),
so adding an environment is writing one file in ``cartan/harness/environments/``.

Importing the environment modules is cheap: they import numpy and the standard library at
the top and gymnasium, highway-env and torch only inside the functions that use them, so the
command line's ``--help`` can list the environments and their defaults without loading a
simulator.
"""

from __future__ import annotations

import importlib
import pkgutil
import threading
from dataclasses import dataclass, field
from typing import Callable, Mapping

__all__ = ["GYM_PREFIX", "EnvDefaults", "Environment", "register", "unregister", "rediscover",
           "get", "names", "planning_names", "check_env_name", "all_environments"]

GYM_PREFIX = "gym:"  # gym:<ID>: any registered gymnasium environment, described by a spec

# the cap on updates when an environment does not set its own (cartan.harness.config.TrainConfig
# .updates; tests/test_environments.py checks they agree)
DEFAULT_UPDATES = 20_000


@dataclass(frozen=True)
class EnvDefaults:
    """Per-environment experiment defaults (the paper's widths; data sizes and caps fitted to
    the budget)."""

    frames: dict  # group name -> frame: anything cartan.load_frame takes (relative: see _frame)
    width: int
    sources: tuple[str, ...] = ("goal", "random")  # behaviour policies; the first is the main one
    transitions: int = 60_000  # per dataset
    collect_workers: int = 1  # processes for data collection (parking's simulator is slow)
    updates: int = DEFAULT_UPDATES  # the cap on updates per run
    sweep_arms: tuple[str, ...] = ("baseline", "symmetric", "augmented")
    source_transitions: dict = field(default_factory=dict)  # source -> its datasets' size

    @property
    def policy(self) -> str:
        """The main data source (``cartan collect``'s default policy)."""
        return self.sources[0]


@dataclass(frozen=True)
class Environment:
    """Everything cartan knows about one environment (or, with ``prefix``, a family of them
    named ``<prefix><ID>``).

    * ``adapter(**options)`` builds its :class:`~cartan.harness.environments.EnvAdapter` (for a
      family: ``adapter(ID, **options)``); the adapter sets states (``set_state``,
      ``admissible``) as well as stepping;
    * ``policies``: its scripted behaviour policies, name -> ``factory(adapter, **kwargs)``
      (``random`` is every environment's and need not be listed);
    * ``task()``: its planning task (:class:`~cartan.harness.environments.PlanTask`: the reward
      the planner maximises, the environment's own step reward, the success test), or ``None``;
    * ``defaults``: the experiment's defaults (:class:`EnvDefaults`: frames, i.e. the default
      spec's generated module, width, data sources and sizes, the cap on updates);
    * ``spec``: the shipped spec of its symmetry (what ``cartan check-symmetry`` is run with);
    * ``description``: one line for listings.
    """

    name: str
    adapter: Callable
    defaults: EnvDefaults
    policies: Mapping[str, Callable] = field(default_factory=dict)
    task: Callable | None = None
    spec: str | None = None
    description: str = ""
    prefix: bool = False

    def make(self, name: str | None = None, **options):
        """A fresh adapter (``name`` is the full ``<prefix><ID>`` of a family member)."""
        if self.prefix:
            name = self.name if name is None else name
            return self.adapter(name[len(self.name):], **options)
        return self.adapter(**options)


_REGISTRY: dict[str, Environment] = {}
_LOCK = threading.RLock()
_DISCOVERED = False


def register(env: Environment) -> Environment:
    """Add ``env`` to the registry (called once per environment by its module); a second
    environment of the same name is an error."""
    with _LOCK:
        old = _REGISTRY.get(env.name)
        if old is not None and old is not env:
            raise ValueError(f"environment {env.name!r} is registered twice")
        _REGISTRY[env.name] = env
    return env


def unregister(name: str) -> None:
    """Remove environment ``name`` (tests that register a temporary one use it)."""
    with _LOCK:
        _REGISTRY.pop(name, None)


def rediscover() -> None:
    """Forget that the package was scanned: the next lookup imports any module not yet
    imported (after a module was added to the package's path while running)."""
    global _DISCOVERED
    with _LOCK:
        _DISCOVERED = False


def _discover() -> None:
    """Import every environment module of this package once (they register themselves)."""
    global _DISCOVERED
    if _DISCOVERED:
        return
    with _LOCK:
        if _DISCOVERED:
            return
        package = importlib.import_module(__name__.rpartition(".")[0])
        for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda i: i.name):
            if not info.name.startswith("_"):
                importlib.import_module(f"{package.__name__}.{info.name}")
        _DISCOVERED = True


def all_environments() -> tuple[Environment, ...]:
    """Every registered environment, in name order, the ``gym:`` family last."""
    _discover()
    return tuple(sorted(_REGISTRY.values(), key=lambda e: (e.prefix, _ORDER.get(e.name, 99),
                                                            e.name)))


# the order the shipped environments are listed in (help texts, tables)
_ORDER = {"parking": 0, "reacher": 1, "reacher_v5": 2, "ant": 3}


def names() -> tuple[str, ...]:
    """The named environments (not the ``gym:`` family)."""
    return tuple(e.name for e in all_environments() if not e.prefix)


def planning_names() -> tuple[str, ...]:
    """The named environments with a planning task (a reward and a success test)."""
    return tuple(e.name for e in all_environments() if not e.prefix and e.task is not None)


def _family(name: str) -> Environment | None:
    for env in _REGISTRY.values():
        if env.prefix and name.startswith(env.name) and len(name) > len(env.name):
            return env
    return None


def get(name: str) -> Environment:
    """The registered environment ``name`` (``gym:<ID>``: the gym family's entry);
    ``ValueError`` naming the valid ones otherwise."""
    _discover()
    env = _REGISTRY.get(name)
    if env is not None and not env.prefix:
        return env
    env = _family(name)
    if env is None:
        raise ValueError(f"unknown environment {name!r}; valid environments: "
                         f"{', '.join(names())}, or {GYM_PREFIX}<ID> with a spec for any "
                         f"gymnasium environment")
    return env


def check_env_name(name: str) -> None:
    """Raise ``ValueError`` unless ``name`` is a registered environment or ``gym:<ID>``."""
    get(name)
