"""The planner (CEM/MPPI), the planning rewards and ``cartan plan``.

Independent truths: a point mass with an exact model and a quadratic reward, whose optimal
plan is the solution of a linear least-squares problem (numpy); highway-env's own
``compute_reward``/``_is_success`` and the reward its ``step`` returns; the reward gymnasium's
Reacher returns when stepping.
"""

from __future__ import annotations

import csv
import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import cli
from cartan.harness.envs import ParkingAdapter, make_env
from cartan.harness.plan import Planner, PlannerConfig, run_episode
from cartan.harness.rewards import (ParkingTask, ReacherTask, make_task, parking_collisions,
                                    parking_goal_reward, reacher_reward)

DT, LAM = 0.1, 0.05
GOAL = np.array([0.03, -0.02])


def point_mass(x, u):
    """Exact model of x' = x + DT u (a 2D single integrator): delta = DT u."""
    return DT * u


def quadratic_reward(x, u, x_next):
    g = torch.as_tensor(GOAL, dtype=x_next.dtype)
    return -((x_next - g) ** 2).sum(-1) - LAM * (u ** 2).sum(-1)


def optimal_plan(x0: np.ndarray, horizon: int) -> np.ndarray:
    """argmax of sum_t -|x_t - g|^2 - LAM |u_t|^2 with x_t = x0 + DT sum_{s<t} u_s, unconstrained:
    per dimension the least-squares solution of [DT L; sqrt(LAM) I] u = [g - x0; 0]."""
    lower = np.tril(np.ones((horizon, horizon)))
    a = np.vstack([DT * lower, np.sqrt(LAM) * np.eye(horizon)])
    plan = np.zeros((horizon, 2))
    for d in range(2):
        b = np.concatenate([np.full(horizon, GOAL[d] - x0[d]), np.zeros(horizon)])
        plan[:, d] = np.linalg.lstsq(a, b, rcond=None)[0]
    return plan


def plan_return(x0, plan) -> float:
    x, total = np.asarray(x0, float), 0.0
    for u in plan:
        x = x + DT * u
        total += -np.sum((x - GOAL) ** 2) - LAM * np.sum(u ** 2)
    return total


@pytest.mark.parametrize("method", ["cem", "mppi"])
def test_planner_finds_the_analytic_optimum(method):
    horizon = 5
    x0 = np.zeros(2)
    best = optimal_plan(x0, horizon)
    assert np.abs(best).max() < 0.9  # the optimum is inside the box: no bound is active
    cfg = PlannerConfig(method=method, horizon=horizon, population=400, iterations=12,
                        elites=40, min_std=0.0, temperature=0.1)
    planner = Planner(point_mass, quadratic_reward, -np.ones(2), np.ones(2), cfg, seed=3,
                      dtype=torch.float64)
    plan = planner.plan(x0).numpy()
    assert np.abs(plan - best).max() < 0.03
    # the plan's return is within 1e-3 (relative) of the optimum's, never above it
    opt, got = plan_return(x0, best), plan_return(x0, plan)
    assert got <= opt + 1e-12
    assert (opt - got) < 1e-3 * abs(opt)


def test_closed_loop_drives_the_point_mass_to_the_goal():
    planner = Planner(point_mass, quadratic_reward, -np.ones(2), np.ones(2),
                      PlannerConfig(horizon=5), seed=0)
    x = np.array([-0.15, 0.12])
    first = planner.act(x)
    assert np.all(np.sign(first) == np.sign(GOAL - x))  # towards the goal
    x = x + DT * first
    for _ in range(30):
        x = x + DT * planner.act(x)
    assert np.linalg.norm(x - GOAL) < 5e-3


def test_one_model_call_per_horizon_step_for_the_whole_population():
    calls = []

    def model(x, u):
        calls.append((tuple(x.shape), tuple(u.shape), x.dtype))
        return DT * u

    cfg = PlannerConfig(horizon=7, population=33, iterations=3, elites=5)
    Planner(model, quadratic_reward, -np.ones(2), np.ones(2), cfg).plan(np.zeros(2))
    assert calls == [((33, 2), (33, 2), torch.float32)] * (3 * 7)


def test_bounds_seed_and_warm_start():
    low, high = np.array([-1.0, 0.0]), np.array([1.0, 2.0])
    seen = []

    def push_up(x, u, x_next):  # the best action is the box's upper corner
        seen.append(u.clone())
        return u.sum(-1)

    cfg = PlannerConfig(horizon=4, population=256, iterations=15, elites=32)
    planner = Planner(point_mass, push_up, low, high, cfg, seed=1)
    plan = planner.plan(np.zeros(2))
    u = torch.cat(seen)
    assert bool(torch.all(u >= torch.as_tensor(low, dtype=u.dtype)))
    assert bool(torch.all(u <= torch.as_tensor(high, dtype=u.dtype)))
    assert np.allclose(plan.numpy(), high, atol=0.05)

    # the same seed gives the same action
    x0 = np.array([0.1, 0.0])
    a = Planner(point_mass, quadratic_reward, -np.ones(2), np.ones(2), seed=7)
    b = Planner(point_mass, quadratic_reward, -np.ones(2), np.ones(2), seed=7)
    assert np.array_equal(a.act(x0), b.act(x0))
    # warm start: after acting, the mean is the plan shifted by one step (midpoint appended)
    # and the std is back to its initial value
    planned = Planner(point_mass, quadratic_reward, -np.ones(2), np.ones(2), seed=7).plan(x0)
    assert torch.equal(a.mean[:-1], planned[1:])
    assert torch.equal(a.mean[-1], torch.zeros(2))
    assert torch.equal(a.std, torch.full((10, 2), 0.5))


def test_bad_planner_settings():
    with pytest.raises(ValueError, match="unknown planner method"):
        PlannerConfig(method="random")
    with pytest.raises(ValueError, match="elites"):
        PlannerConfig(population=10, elites=20)
    with pytest.raises(ValueError, match="high > low"):
        Planner(point_mass, quadratic_reward, np.ones(2), np.ones(2))


# ---------------------------------------------------------------------------------------------
# rewards against the environments' own
# ---------------------------------------------------------------------------------------------

def test_parking_reward_is_highway_envs_own():
    adapter = ParkingAdapter(fast=False)
    env = adapter.make(seed=0)
    core = env.unwrapped
    task = ParkingTask()
    rng = np.random.default_rng(0)
    checked = crashes = parked = 0
    for episode in range(6):
        obs, _ = env.reset(seed=episode)
        for step in range(40):
            # drive car 1 towards its goal now and then, so that some states are parked
            action = (rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2))
            obs, reward, terminated, truncated, info = env.step(action)
            x = ParkingAdapter.official_state(obs)
            cars_crashed = {"crashed": [v.crashed for v in core.controlled_vehicles]}
            # the environment's step reward, from the observation and the crash flags
            assert task.step_reward(None, None, x, cars_crashed) == pytest.approx(reward, abs=1e-9)
            # each car's goal reward and success test, as highway-env computes them
            for k in range(2):
                own = core.compute_reward(obs[k]["achieved_goal"], obs[k]["desired_goal"], {})
                ours = parking_goal_reward(x[6 * k:6 * k + 6], x[12 + 6 * k:18 + 6 * k])
                assert ours == pytest.approx(own, abs=1e-12)
                assert task.parked(x)[k] == bool(info["is_success"][k])
            # the planner's torch reward: the sum of both cars' goal rewards (plus the predicted
            # crashes' collision reward, tested on its own below)
            xt = torch.as_tensor(x)
            both = sum(core.compute_reward(o["achieved_goal"], o["desired_goal"], {}) for o in obs)
            goals_only = ParkingTask(collisions=False).reward(xt, None, xt)
            assert float(goals_only) == pytest.approx(both, abs=1e-12)
            predicted = float(parking_collisions(xt).sum())
            assert float(task.reward(xt, None, xt)) == pytest.approx(both - 5 * predicted)
            checked += 1
            crashes += any(cars_crashed["crashed"])
            if terminated or truncated:
                break
    # a parked state, built with set_state: the success test agrees with highway-env's
    x = adapter.reset(seed=1)
    x = x.copy()
    x[0:2], x[4:6] = x[12:14] + np.array([0.004, 0.0]), x[16:18]
    x = adapter.set_state(x)
    obs, _, _, _, info = env.step((np.zeros(2), np.zeros(2)))
    x = ParkingAdapter.official_state(obs)
    parked += task.parked(x)[0]
    assert task.parked(x)[0] == bool(info["is_success"][0]) is True
    assert checked > 50 and crashes > 0 and parked == 1
    adapter.close()


@pytest.mark.parametrize("env_id, n", [("Reacher-v4", 11), ("Reacher-v5", 10)])
def test_reacher_reward_is_gymnasiums_own(env_id, n):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id)
    x, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    task = make_task("reacher" if n == 11 else "reacher_v5")
    for _ in range(60):
        u = rng.uniform(-1, 1, 2)
        x_next, reward, terminated, truncated, _ = env.step(u)
        assert x.shape == (n,)
        assert task.step_reward(x, u, x_next, {}) == pytest.approx(reward, abs=1e-12)
        t = float(task.reward(torch.as_tensor(x)[None], torch.as_tensor(u)[None],
                              torch.as_tensor(x_next)[None])[0])
        assert t == pytest.approx(reward, abs=1e-12)
        x = x_next
        if terminated or truncated:
            x, _ = env.reset()
    env.close()
    assert reacher_reward(np.zeros(n), np.array([0.5, 0.5])) == pytest.approx(-0.5)


def test_run_episode_reports_the_environment_s_return():
    """The closed loop's return is the sum of the rewards gymnasium returns for the same
    actions from the same reset."""
    adapter = make_env("reacher")
    actions = []
    step = adapter.step

    def recording_step(u):
        actions.append(np.array(u))
        return step(u)

    adapter.step = recording_step
    planner = Planner(lambda x, u: torch.zeros_like(x), ReacherTask().reward, adapter.action_low,
                      adapter.action_high, PlannerConfig(horizon=3, population=32, iterations=2,
                                                         elites=4), seed=0)
    r = run_episode(adapter, planner, ReacherTask(), seed=5)
    adapter.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("Reacher-v4")
    env.reset(seed=5)
    total = sum(env.step(u)[1] for u in actions)
    env.close()
    assert r["length"] == r["steps"] == len(actions) == 50
    assert r["return"] == pytest.approx(total, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------------

def test_quick_plan_command_end_to_end(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the quick experiment caches its dataset under ./data
    out = tmp_path / "plan"
    assert cli.main(["plan", "reacher", "--quick", "--out", str(out), "-q"]) == 0
    for name in ("planning.md", "planning.csv", "episodes.csv", "success_vs_fraction.png",
                 "summary.json"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader(open(out / "planning.csv")))
    from cartan.harness.config import QUICK

    # every fraction the quick experiment trains (its data-efficiency runs and the full data)
    assert {(r["arm"], float(r["fraction"])) for r in rows} == {
        (a, float(f)) for a in ("baseline", "symmetric") for f in QUICK["fractions"]}
    for r in rows:
        assert 0.0 <= float(r["success_reached"]) <= 1.0
        assert float(r["return"]) < 0.0
        assert float(r["total_ms"]) >= float(r["model_ms"]) > 0.0
    episodes = list(csv.DictReader(open(out / "episodes.csv")))
    assert len(episodes) == 4 * 2
    summary = json.loads((out / "summary.json").read_text())
    assert str(tmp_path) not in (out / "summary.json").read_text()
    assert summary["experiment"]["episodes"] == 2
    md = (out / "planning.md").read_text()
    assert "Headline" in md and "symmetric at 10%" in md


def test_plan_bad_input_exits_2(tmp_path, capsys):
    assert cli.main(["plan", "cartpole"]) == 2
    assert "unknown environment" in capsys.readouterr().err
    assert cli.main(["plan", "reacher", "--models", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "run `cartan experiment reacher` first" in err and len(err.splitlines()) == 1
    for argv, what in ((["--fractions", "0"], "--fractions"), (["--fractions", "150%"], "--fractions"),
                       (["--episodes", "0"], "--episodes"), (["--method", "pso"], "--method")):
        with pytest.raises(SystemExit) as exc:
            cli.main(["plan", "reacher"] + argv)
        assert exc.value.code == 2
        assert what in capsys.readouterr().err
    # a folder with models but not of this environment, and an arm it did not train
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "baseline_d1_s0.pt").write_bytes(b"")
    (tmp_path / "summary.json").write_text(json.dumps(
        {"config": {"env": "reacher", "arms": ["baseline"], "frames": {}, "seeds": 1,
                    "depths": [1], "fractions": [], "efficiency_depths": []},
         "runs": [{"model": "models/baseline_d1_s0.pt"}, {"model": "models/baseline_d1_s0_f0.01.pt"}]}))
    assert cli.main(["plan", "parking", "--models", str(tmp_path)]) == 2
    assert "not 'parking'" in capsys.readouterr().err
    assert cli.main(["plan", "reacher", "--models", str(tmp_path), "--arms", "symmetric"]) == 2
    assert "not trained" in capsys.readouterr().err
    # a model the summary does not list is not planned with, even where its file exists
    (tmp_path / "models" / "baseline_d1_s0_f0.1.pt").write_bytes(b"")
    assert cli.main(["plan", "reacher", "--models", str(tmp_path), "--fractions", "10%"]) == 2
    assert "lists no run with the model models/baseline_d1_s0_f0.1.pt" in capsys.readouterr().err
    assert cli.main(["plan", "reacher", "--models", str(tmp_path), "--fractions", "1%"]) == 2
    assert "lacks 1 model" in capsys.readouterr().err


@pytest.mark.parametrize("car1, car2, crashed", [
    ((0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (True, True)),  # nose to tail, overlapping
    ((0.0, 0.0, np.pi / 2), (4.0, 0.0, np.pi / 2), (False, False)),  # side by side, 4 m apart
    ((0.0, 19.8, 0.0), (-15.0, 0.0, 0.0), (True, False)),  # across the wall at y = 20.5
    ((0.0, 17.0, np.pi / 2), (-15.0, 0.0, 0.0), (False, False)),  # 1 m from the wall
    ((33.0, 0.0, 0.0), (-15.0, 0.0, 0.0), (True, False)),  # nose in the wall at x = 34.5
])
def test_parking_collisions_match_highway_env(car1, car2, crashed):
    """The planner's geometric crash test against highway-env's own collision check (set the
    cars, step once standing still, read the crash flags), on clear cases."""
    adapter = ParkingAdapter()
    x = adapter.reset(seed=0).reshape(4, 6).copy()
    for k, (px, py, h) in enumerate((car1, car2)):
        x[k] = [px / 100, py / 100, 0.0, 0.0, np.cos(h), np.sin(h)]
    x = adapter.set_state(x.reshape(-1))
    adapter.step(np.zeros(4))
    assert tuple(adapter.info["crashed"]) == crashed
    predicted = parking_collisions(torch.as_tensor(x)).numpy()
    assert tuple(bool(c) for c in predicted) == crashed
    adapter.close()


def test_plan_reads_only_the_models_summary_json_lists(tmp_path, capsys):
    """A smaller experiment rerun into an old folder leaves the old run's *_s1.pt behind: plan
    must not pick it up (issue 21, item 5), whatever --seeds asks for."""
    (tmp_path / "models").mkdir()
    for name in ("baseline_d1_s0.pt", "baseline_d1_s1.pt"):  # s1: left by an older, bigger run
        (tmp_path / "models" / name).write_bytes(b"")
    (tmp_path / "summary.json").write_text(json.dumps(
        {"config": {"env": "reacher", "arms": ["baseline"], "frames": {}, "seeds": 1,
                    "depths": [1], "fractions": [], "efficiency_depths": [1]},
         "runs": [{"model": "models/baseline_d1_s0.pt"}]}))
    for seeds in ("2", "1,2"):
        code = cli.main(["plan", "reacher", "--models", str(tmp_path), "--arms", "baseline",
                         "--fractions", "100%", "--seeds", seeds, "-q", "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err
        assert code == 2 and "lists no run with the model models/baseline_d1_s1.pt" in err, err
        assert err.count("\n") == 1
    assert not (tmp_path / "out").exists()
