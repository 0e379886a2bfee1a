"""Small simulators whose symmetries are known by construction, for tests/test_discover.py.

Each is an :class:`~cartan.harness.envs.EnvAdapter` with the interface ``cartan discover`` uses
(reset, step, set_state, admissible, action box, names) and numpy dynamics, so the search's
mechanisms and statistics are tested in milliseconds per state, against the truth:

* :class:`PointMass`: a puck on a plane, pushed by a world-frame force, with quadratic drag;
  with ``wall`` a wall at x = ``wall`` that it bounces off. Without the wall its symmetry is
  SE(2) acting on position, velocity and the force (the controls turn with it; the action box
  is not enforced); the wall breaks the x translation and the rotation, only for states and
  elements that reach it.
* :class:`Unicycle`: position and heading (an angle, or its cos/sin pair), driven in its own
  frame: SE(2), controls unchanged.
* :class:`Pendulum`: an angle under gravity, torque-driven: no continuous symmetry; the angle is
  2 pi periodic.
"""

from __future__ import annotations

import numpy as np

from cartan.harness.envs import EnvAdapter


class Toy(EnvAdapter):
    """Common part: a state vector, a seeded reset, a step function."""

    dt = 0.05

    def __init__(self) -> None:
        super().__init__()
        self.x = np.zeros(len(self.state_names))
        self.rng = np.random.default_rng(0)

    def make(self, seed=None):
        return None

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)
        self.x = self.initial(self.rng)
        self.info = {}
        return self.x.copy()

    def step(self, u):
        self.x = self.advance(self.x, np.asarray(u, dtype=np.float64))
        return self.x.copy(), False, False

    def set_state(self, x):
        self.x = self.project(np.asarray(x, dtype=np.float64).copy())
        return self.x.copy()

    def project(self, x):
        return x

    def close(self):
        pass


class PointMass(Toy):
    name = "point_mass"
    state_names = ("x", "y", "vx", "vy")
    control_names = ("fx", "fy")

    def __init__(self, wall: float | None = None) -> None:
        super().__init__()
        self.wall = wall

    def initial(self, rng):
        return np.concatenate([rng.normal(0, 0.5, 2), rng.normal(0, 0.5, 2)])

    def advance(self, x, u):
        p, v = x[:2], x[2:]
        v = v + self.dt * (u - 0.3 * np.linalg.norm(v) * v)
        p = p + self.dt * v
        if self.wall is not None and p[0] > self.wall:
            p = np.array([2 * self.wall - p[0], p[1]])
            v = np.array([-v[0], v[1]])
        return np.concatenate([p, v])


class Unicycle(Toy):
    """x, y and heading theta (or its cos and sin with ``circle=True``); controls: forward speed
    and turn rate, in the unicycle's frame."""

    name = "unicycle"
    control_names = ("speed", "turn")

    def __init__(self, circle: bool = False) -> None:
        self.circle = circle
        self.state_names = ("x", "y", "c", "s") if circle else ("x", "y", "theta")
        super().__init__()

    def initial(self, rng):
        a = rng.uniform(-np.pi, np.pi)
        p = rng.normal(0, 1.0, 2)
        return np.array([*p, np.cos(a), np.sin(a)]) if self.circle else np.array([*p, a])

    def heading(self, x):
        return np.arctan2(x[3], x[2]) if self.circle else x[2]

    def advance(self, x, u):
        a = self.heading(x)
        p = x[:2] + self.dt * u[0] * np.array([np.cos(a), np.sin(a)])
        b = a + self.dt * u[1]
        return np.array([*p, np.cos(b), np.sin(b)]) if self.circle else np.array([*p, b])

    def project(self, x):
        if self.circle:  # the simulator holds an angle: it sets the heading from atan2
            a = np.arctan2(x[3], x[2])
            return np.array([x[0], x[1], np.cos(a), np.sin(a)])
        return x


class Pendulum(Toy):
    name = "pendulum"
    state_names = ("theta", "omega")
    control_names = ("torque",)

    def initial(self, rng):
        return np.array([rng.uniform(-np.pi, np.pi), rng.normal(0, 1.0)])

    def advance(self, x, u):
        omega = x[1] + self.dt * (-9.81 * np.sin(x[0]) - 0.1 * x[1] + u[0])
        return np.array([x[0] + self.dt * omega, omega])


class Pucks(Toy):
    """``k`` point masses (tests/discover_systems.PointMass without the wall) that do not
    interact, pushed by their own world-frame forces, in a round arena the adapter admits
    only the inside of (radius 3): each puck's SE(2) is a symmetry there, 3 k parameters."""

    name = "pucks"

    def __init__(self, k: int = 3) -> None:
        self.k = k
        self.state_names = tuple(f"{c}{i}" for i in range(k) for c in ("x", "y", "vx", "vy"))
        self.control_names = tuple(f"{c}{i}" for i in range(k) for c in ("fx", "fy"))
        super().__init__()

    def initial(self, rng):
        return np.concatenate([np.concatenate([rng.normal(0, 0.3, 2), rng.normal(0, 0.5, 2)])
                               for _ in range(self.k)])

    def advance(self, x, u):
        out = []
        for i in range(self.k):
            p, v = x[4 * i:4 * i + 2], x[4 * i + 2:4 * i + 4]
            v = v + self.dt * (u[2 * i:2 * i + 2] - 0.3 * np.linalg.norm(v) * v)
            out.append(np.concatenate([p + self.dt * v, v]))
        return np.concatenate(out)

    def admissible(self, x):
        p = np.asarray(x).reshape(self.k, 4)[:, :2]
        return bool(np.all(np.hypot(p[:, 0], p[:, 1]) < 3.0))
