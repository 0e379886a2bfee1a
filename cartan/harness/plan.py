"""Model-predictive control with a learned dynamics model: CEM and MPPI in torch.

The planner searches over action sequences of ``horizon`` steps for the one whose predicted
return is highest, applies its first action, and plans again at the next step (receding
horizon). Every candidate sequence of the population is rolled out at once: one model call per
horizon step for the whole population, ``model(x, u) -> delta`` with x (P, n), u (P, m).

Any :class:`cartan.nn.Dynamics` works (the baseline MLP, the symmetric Delta F, the ensembles,
whose ``forward`` is the mean delta), and in fact any callable ``model(x, u) -> delta``.

* **CEM** (cross-entropy method): sample ``population`` sequences from a diagonal Gaussian
  (clipped to the action box), keep the ``elites`` best, refit mean and std to them (smoothed by
  ``alpha``: new = alpha * old + (1 - alpha) * elite statistic), ``iterations`` times.
* **MPPI** (model-predictive path integral): the same sampling; mean and std become the
  mean and std of all samples weighted by ``softmax(returns / temperature)``, the returns first
  standardised (so ``temperature`` is in units of the population's return spread), smoothed
  by ``alpha`` as for CEM (the std adapts: MPPI with covariance adaptation).

Warm start: after each control step the mean is shifted by one step (the last step gets the
box's midpoint) and the std is reset. Randomness comes only from the planner's own seeded
``torch.Generator``; computation is in the model's dtype (float32 for the saved models).

Shapes: a state is (n,), a plan (horizon, m); rewards take ``(x, u, x_next)`` batched as
(P, n), (P, m), (P, n) and return (P,).

Timing: :attr:`Planner.timing` accumulates seconds spent in the model calls and in the whole
``act``; :func:`timed_frame` additionally measures the frame's share (``canonicalize`` and
``reconstruct`` of an equivariant model) for the benchmark and the experiment.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from cartan import circle

__all__ = ["PlannerConfig", "Planner", "PlanTiming", "rollout_returns", "timed_frame",
           "run_episode"]

METHODS = ("cem", "mppi")


@dataclass(frozen=True)
class PlannerConfig:
    """Settings of the planner (the defaults are the ones the experiment uses)."""

    method: str = "cem"  # "cem" or "mppi"
    horizon: int = 10  # steps per planned sequence
    population: int = 200  # candidate sequences per iteration
    iterations: int = 4  # refits of the sampling distribution per control step
    elites: int = 20  # CEM: sequences the distribution is refitted to
    alpha: float = 0.1  # smoothing of the refit (0: take the elite statistics as they are)
    init_std: float = 0.5  # initial std, as a fraction of the action box's half-width
    min_std: float = 0.02  # the std never falls below this fraction of the half-width
    temperature: float = 0.5  # MPPI: softmax temperature on standardised returns

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown planner method {self.method!r}; valid: {', '.join(METHODS)}")
        for name in ("horizon", "population", "iterations", "elites"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"planner {name} must be a positive integer, got "
                                 f"{getattr(self, name)}")
        if self.elites > self.population:
            raise ValueError(f"planner elites ({self.elites}) exceed the population "
                             f"({self.population})")
        if not 0.0 <= self.alpha < 1.0 or self.init_std <= 0 or self.min_std < 0 \
                or self.temperature <= 0:
            raise ValueError("planner needs 0 <= alpha < 1, init_std > 0, min_std >= 0, "
                             "temperature > 0")


@dataclass
class PlanTiming:
    """Seconds accumulated over control steps: ``total`` (whole ``act`` calls), ``model``
    (inside the model calls, frame included) and ``frame`` (canonicalize + reconstruct, when
    measured with :func:`timed_frame`); ``steps`` counts the control steps."""

    steps: int = 0
    total: float = 0.0
    model: float = 0.0
    frame: float = 0.0

    def per_step(self) -> dict:
        """Milliseconds per control step: total, model (without the frame), frame, planner
        (total minus model: sampling, rewards, refits)."""
        k = max(self.steps, 1)
        return {"total_ms": 1e3 * self.total / k, "model_ms": 1e3 * (self.model - self.frame) / k,
                "frame_ms": 1e3 * self.frame / k, "planner_ms": 1e3 * (self.total - self.model) / k}


def rollout_returns(model: Callable, reward: Callable, x0: torch.Tensor, actions: torch.Tensor,
                    timing: PlanTiming | None = None) -> torch.Tensor:
    """Predicted return of each action sequence from state ``x0``.

    ``x0`` (n,), ``actions`` (P, H, m) -> (P,): sum over t of ``reward(x_t, u_t, x_{t+1})`` with
    ``x_{t+1} = x_t + model(x_t, u_t)``, its angle components (the model's ``angles``, see
    :mod:`cartan.circle`) wrapped to (-pi, pi] before the reward sees them; one model call per
    step for all P sequences."""
    pop, horizon, _ = actions.shape
    angles = tuple(getattr(model, "angles", ()))
    x = x0.expand(pop, -1)
    total = torch.zeros(pop, dtype=actions.dtype)
    for t in range(horizon):
        u = actions[:, t]
        start = time.perf_counter()
        x_next = circle.on_circle(x + model(x, u), angles)
        if timing is not None:
            timing.model += time.perf_counter() - start
        total = total + reward(x, u, x_next)
        x = x_next
    return total


class Planner:
    """Receding-horizon CEM/MPPI over a learned model.

    ``model(x, u) -> delta`` (a :class:`cartan.nn.Dynamics`); ``reward(x, u, x_next) -> (P,)``
    (see :mod:`cartan.harness.rewards`); ``action_low``/``action_high`` (m,) the action box;
    ``seed`` seeds the planner's own ``torch.Generator``."""

    def __init__(self, model: Callable, reward: Callable, action_low, action_high,
                 config: PlannerConfig = PlannerConfig(), seed: int = 0,
                 dtype: torch.dtype | None = None):
        self.model, self.reward, self.config = model, reward, config
        if dtype is None:
            ref = getattr(model, "in_mean", None)
            dtype = ref.dtype if isinstance(ref, torch.Tensor) else torch.float32
        self.dtype = dtype
        self.low = torch.as_tensor(np.asarray(action_low, dtype=np.float64), dtype=dtype)
        self.high = torch.as_tensor(np.asarray(action_high, dtype=np.float64), dtype=dtype)
        if self.low.shape != self.high.shape or self.low.ndim != 1 or \
                not bool(torch.all(self.high > self.low)):
            raise ValueError("action_low and action_high must be (m,) with high > low")
        self.mid, self.half = (self.high + self.low) / 2, (self.high - self.low) / 2
        self.generator = torch.Generator().manual_seed(int(seed))
        self.timing = PlanTiming()
        self.reset()

    @property
    def m(self) -> int:
        return int(self.low.shape[0])

    def reset(self) -> None:
        """Forget the warm start (call at the start of an episode)."""
        h = self.config.horizon
        self.mean = self.mid.expand(h, -1).clone()
        self.std = (self.config.init_std * self.half).expand(h, -1).clone()

    @torch.no_grad()
    def plan(self, x) -> torch.Tensor:
        """The planned action sequence (horizon, m) from state ``x`` (n,), starting from the
        current (warm-started) distribution; leaves the refitted mean in ``self.mean``."""
        cfg = self.config
        x0 = torch.as_tensor(np.asarray(x), dtype=self.dtype)
        mean, std = self.mean, self.std
        floor = cfg.min_std * self.half
        for _ in range(cfg.iterations):
            eps = torch.randn((cfg.population, cfg.horizon, self.m), generator=self.generator,
                              dtype=self.dtype)
            actions = torch.maximum(torch.minimum(mean + std * eps, self.high), self.low)
            actions[0] = mean  # the current mean is always a candidate
            returns = rollout_returns(self.model, self.reward, x0, actions, self.timing)
            returns = torch.nan_to_num(returns, nan=-torch.inf)
            if cfg.method == "cem":
                elite = actions[torch.topk(returns, cfg.elites).indices]
                new_mean, new_std = elite.mean(dim=0), elite.std(dim=0, unbiased=False)
            else:
                finite = torch.isfinite(returns)
                r = torch.where(finite, returns, returns[finite].min() if bool(finite.any())
                                else torch.zeros(()))
                z = (r - r.mean()) / r.std(unbiased=False).clamp_min(1e-12)
                w = torch.softmax(z / cfg.temperature, dim=0)
                new_mean = torch.einsum("p,phm->hm", w, actions)
                new_std = torch.einsum("p,phm->hm", w, (actions - new_mean) ** 2).sqrt()
            mean = cfg.alpha * mean + (1 - cfg.alpha) * new_mean
            std = torch.maximum(cfg.alpha * std + (1 - cfg.alpha) * new_std, floor)
        self.mean, self.std = mean, std
        return mean

    def act(self, x) -> np.ndarray:
        """Plan from ``x`` and return the first action (m,) as float64; shift the warm start."""
        start = time.perf_counter()
        sequence = self.plan(x)
        action = sequence[0].to(torch.float64).numpy().copy()
        self.mean = torch.cat([sequence[1:], self.mid[None]], dim=0)
        self.std = (self.config.init_std * self.half).expand(self.config.horizon, -1).clone()
        self.timing.total += time.perf_counter() - start
        self.timing.steps += 1
        return action


class _TimedFrame:
    """A frame module seen through a stopwatch: canonicalize and reconstruct add their time to
    ``timing.frame``; every other attribute is the module's."""

    def __init__(self, frame, timing: PlanTiming):
        self._frame, self._timing = frame, timing

    def __getattr__(self, name):
        value = getattr(self._frame, name)
        if name not in ("canonicalize", "reconstruct"):
            return value

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return value(*args, **kwargs)
            finally:
                self._timing.frame += time.perf_counter() - start
        return timed


@contextlib.contextmanager
def timed_frame(model, timing: PlanTiming):
    """Within the block, the frame calls of an equivariant ``model`` (one with a ``frame``
    attribute) add their seconds to ``timing.frame``; a model without a frame is unchanged."""
    frame = getattr(model, "frame", None)
    if frame is None:
        yield model
        return
    model.frame = _TimedFrame(frame, timing)
    try:
        yield model
    finally:
        model.frame = frame


def run_episode(adapter, planner: Planner, task, seed: int, max_steps: int | None = None) -> dict:
    """One closed-loop episode: ``adapter`` (a :mod:`cartan.harness.envs` adapter: ``reset``,
    ``step``, ``info``) driven by ``planner`` from a reset with ``seed``; ``task`` a
    :class:`cartan.harness.rewards.PlanTask`.

    The environment's own episode ends at its ``terminated`` or ``truncated``: ``return`` (the
    sum of ``task.step_reward``) and ``length`` count its steps. The loop goes on past a
    ``terminated`` (parking: car 1 parked) until ``task.finished``, a truncation or
    ``max_steps`` (default ``task.max_steps``), so that flags such as "both cars parked" can
    still become true. Returns ``{"return", "length", "steps", "success": {name: bool},
    "env_s"}`` (``steps``: control steps run, ``env_s``: seconds in ``adapter.step``)."""
    max_steps = task.max_steps if max_steps is None else int(max_steps)
    x = adapter.reset(seed=seed)
    planner.reset()
    total, length, env_open, env_s = 0.0, 0, True, 0.0
    ever = {name: False for name in task.success_names}
    flags = dict(ever)
    steps = 0
    for steps in range(1, max_steps + 1):
        u = planner.act(x)
        start = time.perf_counter()
        x_next, terminated, truncated = adapter.step(u)
        env_s += time.perf_counter() - start
        info = adapter.info
        if env_open:
            total += task.step_reward(x, u, x_next, info)
            length = steps
            env_open = not (terminated or truncated)
        flags = task.flags(x_next, info)
        ever = {k: ever[k] or flags[k] for k in ever}
        x = x_next
        if truncated or task.finished(flags, info):
            break
    success = flags if task.success_at_end else ever
    return {"return": total, "length": length, "steps": steps,
            "success": {k: bool(v) for k, v in success.items()}, "env_s": env_s}
