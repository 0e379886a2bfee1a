"""Transition data sets: collection, storage, loading and splitting.

A data set is a static table of transitions ``(x, u, x_next)`` gathered by running a behaviour
policy (:mod:`cartan.harness.policies`) in an environment adapter (:mod:`cartan.harness.environments`).
It is stored as one ``.npz`` file (format ``cartan-transitions``, version 1) with the arrays

* ``x`` (N, n) float64, ``u`` (N, m) float64, ``x_next`` (N, n) float64,
* ``episode`` (N,) int64 (episode id, 0, 1, 2, ... in collection order),
* ``terminated`` (N,) bool, ``truncated`` (N,) bool (the environment's flags for that step),
* optionally ``reward`` (N,) float64, the environment's reward for that step (written by the
  learning sources, e.g. ``sac``, whose data are a replay buffer; files without it are read as
  before, and readers that do not know it ignore it),
* ``meta``: a 0-d string array holding JSON with ``format``, ``version``, ``env``, ``env_id``,
  ``env_config``, ``policy``, ``policy_config``, ``seed``, ``transitions``, ``state_names``,
  ``control_names``, ``episodes`` and ``versions`` (of the simulator packages).

Within an episode ``x_next[i] == x[i + 1]``; at an episode's end ``x_next`` is the true final
state the environment returned (never a placeholder). The last episode is cut when N
transitions are reached, so its last row may have both flags False.

Data sources: the behaviour policies of :mod:`cartan.harness.policies` (``random``, ``goal``)
and its learning sources (``sac``: a Soft Actor-Critic agent trained from scratch; the data set
is its replay buffer, in the order the agent saw it).

Reproducibility: episode ``e`` of a policy's collection with seed ``s`` draws everything (its
reset seed, then every policy action) from its own generator, seeded by
``SeedSequence(s, spawn_key=(e,))``. The same seed therefore gives identical arrays, whether the
episodes are run in one process or spread over several (``workers``); different seeds give
independent data sets (several dataset seeds: one file each, see :func:`dataset_name`). A
learning source is one sequential stream seeded by ``s`` (see
:class:`cartan.harness.policies.SACLearner`): it ignores ``workers`` and gives the same arrays
for the same seed on the same machine and package versions.
"""

from __future__ import annotations

import collections
import contextlib
import json
import multiprocessing
import os
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cartan import files
from cartan.harness.config import check_env_name
from cartan.harness.environments import make_env
from cartan.harness.executor import process_pool
from cartan.harness.policies import LEARNERS, make_learner, make_policy, policy_names

__all__ = [
    "FORMAT",
    "VERSION",
    "DataError",
    "Dataset",
    "episode_generator",
    "run_episode",
    "collect",
    "dataset_name",
    "load",
    "split_by_episode",
]

FORMAT = "cartan-transitions"
VERSION = 1

_ARRAYS = ("x", "u", "x_next", "episode", "terminated", "truncated")
_OPTIONAL = ("reward",)  # arrays a file may hold (version 1 all the same)
_META_KEYS = (
    "format",
    "version",
    "env",
    "env_id",
    "env_config",
    "policy",
    "seed",
    "transitions",
    "state_names",
    "control_names",
    "episodes",
)


class DataError(ValueError):
    """A data file is missing something, has the wrong format, version or shapes."""


@dataclass(frozen=True)
class Dataset:
    """A loaded transition data set (see the module docstring for the arrays)."""

    x: np.ndarray
    u: np.ndarray
    x_next: np.ndarray
    episode: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    meta: dict = field(default_factory=dict)
    path: str | None = None
    reward: np.ndarray | None = None  # (N,) float64 where the source recorded rewards (sac)

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(self.meta["state_names"])

    @property
    def control_names(self) -> tuple[str, ...]:
        return tuple(self.meta["control_names"])

    @property
    def n_episodes(self) -> int:
        return int(self.meta["episodes"])


# --------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------


def episode_generator(seed: int, episode: int) -> np.random.Generator:
    """The random generator of episode ``episode`` in a collection seeded with ``seed``."""
    sequence = np.random.SeedSequence(int(seed), spawn_key=(int(episode),))
    return np.random.Generator(np.random.PCG64(sequence))


def run_episode(env, policy, seed: int, episode: int, max_steps: int | None = None) -> dict:
    """Run one episode and return its arrays (``x``, ``u``, ``x_next``, flags).

    The episode's generator (:func:`episode_generator`) first draws the reset seed, then is
    handed to the policy for every action. ``max_steps`` cuts the episode short.
    """
    rng = episode_generator(seed, episode)
    x = env.reset(seed=int(rng.integers(0, 2**31 - 1)))
    policy.reset(rng)
    xs, us, xns, terms, truncs = [], [], [], [], []
    while max_steps is None or len(xs) < max_steps:
        u = np.asarray(policy(x, rng), dtype=np.float64)
        x_next, terminated, truncated = env.step(u)
        xs.append(x)
        us.append(u)
        xns.append(x_next)
        terms.append(terminated)
        truncs.append(truncated)
        if terminated or truncated:
            break
        x = x_next
    n, m = env.state_dim, env.control_dim
    return {
        "x": np.asarray(xs, dtype=np.float64).reshape(-1, n),
        "u": np.asarray(us, dtype=np.float64).reshape(-1, m),
        "x_next": np.asarray(xns, dtype=np.float64).reshape(-1, n),
        "terminated": np.asarray(terms, dtype=bool),
        "truncated": np.asarray(truncs, dtype=bool),
    }


# Per-process state of a collection worker (environment and policy are built once per process).
_WORKER: dict = {}


def _worker_init(env_name: str, env_options: dict, policy_name: str, policy_options: dict) -> None:
    # An initializer that raises makes multiprocessing.Pool restart workers forever; keep the
    # error and raise it from the first task instead, where the parent sees it.
    try:
        env = make_env(env_name, **env_options)
        env.make()
        _WORKER["env"] = env
        _WORKER["policy"] = make_policy(policy_name, env, **policy_options)
    except Exception as exc:  # noqa: BLE001
        _WORKER["error"] = exc


def _worker_episode(args: tuple[int, int]) -> dict:
    if "error" in _WORKER:
        raise RuntimeError(f"collection worker failed to start: {_WORKER['error']!r}")
    seed, episode = args
    return run_episode(_WORKER["env"], _WORKER["policy"], seed, episode)


def _start_method() -> str:
    """Process start method for workers: fork where available (no re-import of ``__main__``,
    so scripts without a ``__main__`` guard work), else spawn."""
    return "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"


def _check_names(env_name: str, policy_name: str) -> None:
    check_env_name(env_name)
    if policy_name not in policy_names():
        raise ValueError(f"unknown policy {policy_name!r}; valid policies: "
                         f"{', '.join(policy_names())}")


def dataset_name(env_name: str, policy: str, transitions: int, seed: int) -> str:
    """The file name of a collection: ``<env>_<policy>_<N>_seed<S>.npz`` (``:`` of ``gym:<ID>``
    as ``_``); one file per data source, size and seed."""
    return f"{env_name.replace(':', '_')}_{policy}_{int(transitions)}_seed{int(seed)}.npz"


def _versions(learning: bool = False) -> dict:
    out = {}
    packages = ("gymnasium", "highway-env", "mujoco", "numpy")
    for package in packages + (("stable-baselines3", "torch") if learning else ()):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    return out


def collect(
    env_name: str,
    transitions: int,
    policy: str,
    seed: int,
    path: str | os.PathLike,
    progress: bool = True,
    workers: int = 1,
    env_options: dict | None = None,
    policy_options: dict | None = None,
) -> Path:
    """Collect ``transitions`` transitions and write them to ``path`` (an ``.npz`` file).

    Runs episodes of environment ``env_name`` under policy ``policy`` until ``transitions``
    transitions are gathered (the last episode is cut there), showing a progress bar with
    the rate in transitions/s unless ``progress`` is False. ``workers > 1`` runs episodes in
    that many processes; the data are the same as with one. ``env_options`` and
    ``policy_options`` are passed to the adapter and policy constructors (e.g.
    ``{"fast": False}`` for parking's official observation, ``{"noise": 0.1}``).

    ``policy`` is a behaviour policy (``random``, ``goal``) or a learning source (``sac``: a
    Soft Actor-Critic agent trained from scratch for ``transitions`` steps, whose replay buffer,
    rewards included, is the data set; it runs in this process whatever ``workers`` says and
    ``policy_options`` are its hyper-parameters, see
    :class:`cartan.harness.policies.SACLearner`).

    The file is written all or nothing (:mod:`cartan.files`); a ``path`` that cannot be written
    (a folder, a device such as ``/dev/null``, a FIFO, a dangling link, a path through a file) is
    refused with :class:`cartan.CartanError` before collecting. Returns its path. Raises
    ``ValueError`` for an unknown environment or policy, or a bad count.
    """
    _check_names(env_name, policy)
    files.check_target(path)
    transitions = int(transitions)
    if transitions < 1:
        raise ValueError(f"transitions must be a positive integer, got {transitions}")
    workers = int(workers)
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    seed = int(seed)
    env_options = dict(env_options or {})
    policy_options = dict(policy_options or {})

    if policy in LEARNERS:
        return _collect_learning(env_name, transitions, policy, seed, Path(path), progress,
                                 env_options, policy_options)
    env = make_env(env_name, **env_options)
    pol = make_policy(policy, env, **policy_options)
    chunks: list[dict] = []
    total = 0

    with contextlib.ExitStack() as stack:
        stack.callback(env.close)
        pool = None
        if workers > 1:
            # Start the workers before the progress bar (and its monitor thread) exists.
            pool = stack.enter_context(process_pool(
                workers, _start_method(), _worker_init,
                (env_name, env_options, policy, policy_options)))
        else:
            env.make()
        bar = stack.enter_context(tqdm(
            total=transitions, unit=" transitions", disable=not progress,
            desc=f"{env_name}/{policy}", dynamic_ncols=True,
        ))

        def take(chunk: dict) -> None:
            nonlocal total
            keep = min(len(chunk["x"]), transitions - total)
            chunk = {k: v[:keep] for k, v in chunk.items()}
            chunk["episode"] = np.full(keep, len(chunks), dtype=np.int64)
            chunks.append(chunk)
            total += keep
            bar.update(keep)

        if pool is None:
            while total < transitions:
                take(run_episode(env, pol, seed, len(chunks), max_steps=transitions - total))
        else:
            # A sliding window of episodes in flight, consumed in episode order.
            pending: collections.deque = collections.deque()
            next_episode = 0
            while total < transitions:
                while len(pending) < 2 * workers:
                    pending.append(pool.apply_async(_worker_episode, ((seed, next_episode),)))
                    next_episode += 1
                take(pending.popleft().get())

    arrays = {k: np.concatenate([c[k] for c in chunks]) for k in _ARRAYS}
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "env": env_name,
        "env_id": env.env_id,
        "env_config": env.config,
        "policy": policy,
        "policy_config": pol.config,
        "seed": seed,
        "transitions": transitions,
        "state_names": list(env.state_names),
        "control_names": list(env.control_names),
        "episodes": len(chunks),
        "versions": _versions(),
    }
    return _write(Path(path), arrays, meta)


def _collect_learning(env_name: str, transitions: int, policy: str, seed: int, path: Path,
                      progress: bool, env_options: dict, policy_options: dict) -> Path:
    """:func:`collect` for a learning source: its replay buffer, with a progress bar showing
    the mean return of the last 10 finished episodes."""
    env = make_env(env_name, **env_options)
    learner = make_learner(policy, env, **policy_options)
    config = learner.config  # fails here, before any work, if the package is missing
    returns: collections.deque = collections.deque(maxlen=10)
    episode_return = 0.0
    with contextlib.ExitStack() as stack:
        stack.callback(env.close)
        bar = stack.enter_context(tqdm(
            total=transitions, unit=" transitions", disable=not progress,
            desc=f"{env_name}/{policy}", dynamic_ncols=True, mininterval=0.5,
        ))

        def on_step(reward: float, done: bool) -> None:
            nonlocal episode_return
            episode_return += reward
            if done:
                returns.append(episode_return)
                episode_return = 0.0
                bar.set_postfix_str(f"return {np.mean(returns):.1f}", refresh=False)
            bar.update(1)

        arrays = learner.collect(transitions, seed, on_step)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "env": env_name,
        "env_id": env.env_id,
        "env_config": env.config,
        "policy": policy,
        "policy_config": config,
        "seed": seed,
        "transitions": transitions,
        "state_names": list(env.state_names),
        "control_names": list(env.control_names),
        "episodes": int(arrays["episode"][-1]) + 1,
        "versions": _versions(learning=True),
    }
    return _write(path, arrays, meta)


def _write(path: Path, arrays: dict, meta: dict) -> Path:
    """Write arrays and meta to ``path`` all or nothing (:mod:`cartan.files`)."""
    def savez(fh) -> None:
        np.savez(fh, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)

    return files.write_all({path: savez})[0]


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def load(path: str | os.PathLike) -> Dataset:
    """Load and validate a transition file written by :func:`collect`.

    Raises ``DataError`` (naming the file and what was expected) when the file is not a
    ``cartan-transitions`` file of a supported version, or when arrays are missing or have
    the wrong dtype or shape; ``FileNotFoundError`` when there is no file.
    """
    path = Path(path)

    def fail(message: str) -> DataError:
        return DataError(f"{path}: {message}")

    try:
        with np.load(path, allow_pickle=False) as npz:
            contents = {k: npz[k] for k in npz.files}
    except FileNotFoundError:
        raise
    except Exception as exc:  # not a zip / npz, truncated file, pickled object arrays ...
        raise fail(f"not a readable .npz file ({exc})") from exc

    if "meta" not in contents:
        raise fail("no 'meta' array; expected a cartan-transitions file")
    meta = _read_meta(contents["meta"], fail)
    if meta.get("format") != FORMAT:
        raise fail(f"format is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise fail(f"format version is {meta.get('version')!r}, expected {VERSION} "
                   f"(this cartan reads version {VERSION} only)")
    missing_meta = [k for k in _META_KEYS if k not in meta]
    if missing_meta:
        raise fail(f"meta lacks {', '.join(missing_meta)}")
    _check_meta_types(meta, fail)
    missing = [k for k in _ARRAYS if k not in contents]
    if missing:
        raise fail(f"missing arrays {', '.join(missing)}; expected {', '.join(_ARRAYS)}")

    n, m = len(meta["state_names"]), len(meta["control_names"])
    N = meta["transitions"]
    expected = {
        "x": ((N, n), np.float64),
        "u": ((N, m), np.float64),
        "x_next": ((N, n), np.float64),
        "episode": ((N,), np.int64),
        "terminated": ((N,), np.bool_),
        "truncated": ((N,), np.bool_),
    }
    for name, (shape, dtype) in expected.items():
        a = contents[name]
        if a.shape != shape:
            raise fail(f"array {name!r} has shape {a.shape}, expected {shape} (N={N} transitions, "
                       f"{n} states, {m} controls)")
        if a.dtype != dtype:
            raise fail(f"array {name!r} has dtype {a.dtype}, expected {np.dtype(dtype)}")
    if "reward" in contents:
        a = contents["reward"]
        if a.shape != (N,) or a.dtype != np.float64:
            raise fail(f"array 'reward' has shape {a.shape} and dtype {a.dtype}, expected "
                       f"{(N,)} float64")
    columns = {"x": meta["state_names"], "x_next": meta["state_names"], "u": meta["control_names"]}
    for name in ("x", "u", "x_next") + tuple(k for k in _OPTIONAL if k in contents):
        a = contents[name]
        if not np.all(np.isfinite(a)):
            raise fail(f"array {name!r} holds non-finite values")
        big = np.abs(a) > FLOAT32_MAX  # the models train in float32: such a value would be inf there
        if big.any():
            where = np.argwhere(big.reshape(len(a), -1))[0]
            row, col = int(where[0]), int(where[1])
            at = f"row {row}" + (f", column {col} ({columns[name][col]})" if name in columns else "")
            raise fail(f"array {name!r} holds {a.reshape(len(a), -1)[row, col]:.4g} at {at}, beyond "
                       f"float32's range (|v| <= {FLOAT32_MAX:.4g}), which the models train in")
    _check_episodes(contents, fail)
    episodes = int(np.unique(contents["episode"]).size)
    if episodes != meta["episodes"]:
        raise fail(f"meta says {meta['episodes']} episodes, the 'episode' array holds {episodes}")

    return Dataset(meta=meta, path=str(path), **{k: contents[k] for k in _ARRAYS},
                   **{k: contents[k] for k in _OPTIONAL if k in contents})


FLOAT32_MAX = float(np.finfo(np.float32).max)
MAX_META_DEPTH = 32  # nesting of the meta record's JSON
MAX_META_BYTES = 16 * 1024 * 1024


def _read_meta(array, fail) -> dict:
    """The meta record: a JSON object (RFC 8259: no NaN or Infinity), nested at most
    MAX_META_DEPTH levels."""
    if array.shape != () or array.dtype.kind != "U":
        raise fail(f"'meta' is a {array.dtype} array of shape {array.shape}; expected a 0-d string "
                   f"array holding JSON")
    text = str(array[()])
    if len(text) > MAX_META_BYTES:
        raise fail(f"'meta' is {len(text)} characters; at most {MAX_META_BYTES}")

    def constant(name):
        raise ValueError(f"{name}")

    try:
        meta = json.loads(text, parse_constant=constant)
    except RecursionError:
        raise fail(f"'meta' is nested too deeply (at most {MAX_META_DEPTH} levels)") from None
    except ValueError as exc:
        what = str(exc).splitlines()[0][:120]
        raise fail(f"'meta' is not JSON ({what})") from None
    if not isinstance(meta, dict):
        raise fail("'meta' must hold a JSON object")
    stack = [(meta, 1)]
    while stack:
        item, depth = stack.pop()
        if depth > MAX_META_DEPTH:
            raise fail(f"'meta' is nested too deeply (at most {MAX_META_DEPTH} levels)")
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else ()
        stack.extend((child, depth + 1) for child in children)
    return meta


_META_TYPES = {  # key: (check, what is expected)
    "env": (lambda v: isinstance(v, str), "a string"),
    "env_id": (lambda v: isinstance(v, str), "a string"),
    "policy": (lambda v: isinstance(v, str), "a string"),
    "env_config": (lambda v: isinstance(v, dict), "a JSON object"),
    "seed": (lambda v: isinstance(v, int) and not isinstance(v, bool), "a whole number"),
    "transitions": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1, "a whole number >= 1"),
    "episodes": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1, "a whole number >= 1"),
    "state_names": (lambda v: isinstance(v, list) and v and all(isinstance(t, str) for t in v),
                    "a list of names (strings), one per state component"),
    "control_names": (lambda v: isinstance(v, list) and all(isinstance(t, str) for t in v),
                      "a list of names (strings), one per control component"),
    "policy_config": (lambda v: isinstance(v, dict), "a JSON object"),
    "versions": (lambda v: isinstance(v, dict), "a JSON object"),
}


def _check_meta_types(meta: dict, fail) -> None:
    for key, (ok, expected) in _META_TYPES.items():
        if key in meta and not ok(meta[key]):
            value = meta[key]
            shown = repr(value)[:80] if not isinstance(value, (list, dict)) else f"a {type(value).__name__}"
            raise fail(f"meta {key!r} is {shown}; expected {expected}")


def _check_episodes(contents: dict, fail) -> None:
    """Rows in episode order (ids 0, 1, 2, ... in row order, each episode's rows together) and
    continuous within each episode (a row starts where the row before it ended)."""
    ep = contents["episode"]
    if not len(ep):
        return
    steps = np.diff(ep)
    if ep[0] != 0 or ((steps != 0) & (steps != 1)).any():
        bad = 0 if ep[0] != 0 else int(np.flatnonzero((steps != 0) & (steps != 1))[0]) + 1
        after = f"after episode {ep[bad - 1]}" if bad else "first"
        raise fail(f"rows out of episode order: row {bad} has episode {ep[bad]} {after}; expected "
                   f"episode ids 0, 1, 2, ... in row order, each episode's rows together")
    same = steps == 0
    broken = same & ~np.all(contents["x"][1:] == contents["x_next"][:-1], axis=1)
    if broken.any():
        row = int(np.flatnonzero(broken)[0]) + 1
        raise fail(f"row {row} (episode {ep[row]}) does not start where row {row - 1} ended "
                   f"(x[{row}] != x_next[{row - 1}]): rows out of order within an episode; expected "
                   f"each episode's rows in the order they happened")


# --------------------------------------------------------------------------------------------
# Splitting
# --------------------------------------------------------------------------------------------


def split_by_episode(
    dataset: Dataset | np.ndarray, test_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Split transition indices into train and test sets by whole episodes.

    ``dataset`` is a :class:`Dataset` or its ``episode`` array. ``round(test_fraction *
    episodes)`` episodes (at least one, and at least one left for training) chosen by a
    generator seeded with ``seed`` go to the test set. Returns sorted int64 index arrays
    ``(train_idx, test_idx)``; no episode appears in both.
    """
    episode = dataset.episode if isinstance(dataset, Dataset) else np.asarray(dataset)
    if not 0.0 < float(test_fraction) < 1.0:
        raise ValueError(f"test_fraction must be strictly between 0 and 1, got {test_fraction}")
    ids = np.unique(episode)
    if ids.size < 2:
        raise ValueError(f"need at least 2 episodes to split by episode, got {ids.size}")
    n_test = int(np.clip(round(float(test_fraction) * ids.size), 1, ids.size - 1))
    rng = np.random.default_rng(int(seed))
    test_ids = rng.permutation(ids)[:n_test]
    is_test = np.isin(episode, test_ids)
    return np.flatnonzero(~is_test).astype(np.int64), np.flatnonzero(is_test).astype(np.int64)
