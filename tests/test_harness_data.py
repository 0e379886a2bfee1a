"""Tests of the harness data layer on the real simulators (highway-env parking, MuJoCo Reacher)."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from cartan.errors import CartanError
from cartan.harness.data import (DataError, collect, dataset_name, episode_generator, load,
                                 run_episode, split_by_episode)
from cartan.harness.envs import PARKING_SCALES, ParkingAdapter, make_env, parking_observation
from cartan.harness.policies import make_learner, make_policy

ARRAYS = ("x", "u", "x_next", "episode", "terminated", "truncated")

PARKING_NAMES = [f"{b}_{c}" for b in ("car1", "car2", "goal1", "goal2")
                 for c in ("y", "z", "v_y", "v_z", "h_y", "h_z")]
PARKING_CONTROLS = ["car1_acceleration", "car1_steering", "car2_acceleration", "car2_steering"]


@pytest.fixture(scope="module")
def parking_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "parking.npz"
    return collect("parking", 300, "goal", seed=3, path=path, progress=False)


@pytest.fixture(scope="module")
def reacher_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "reacher.npz"
    return collect("reacher", 300, "goal", seed=3, path=path, progress=False)


def _replay(env_name: str, dataset, episode: int, **env_options) -> np.ndarray:
    """Re-run one stored episode's controls from its reset seed; return the states stepped to."""
    env = make_env(env_name, **env_options)
    rows = np.flatnonzero(dataset.episode == episode)
    rng = episode_generator(dataset.meta["seed"], episode)
    x0 = env.reset(seed=int(rng.integers(0, 2**31 - 1)))
    np.testing.assert_array_equal(x0, dataset.x[rows[0]])
    out = np.array([env.step(u)[0] for u in dataset.u[rows]])
    env.close()
    return out


def _check_structure(d, n, m):
    N = len(d)
    assert d.x.shape == (N, n) and d.x_next.shape == (N, n) and d.u.shape == (N, m)
    assert d.x.dtype == d.u.dtype == d.x_next.dtype == np.float64
    assert d.episode.dtype == np.int64
    assert d.terminated.dtype == d.truncated.dtype == np.bool_
    for a in (d.x, d.u, d.x_next):
        assert np.all(np.isfinite(a))
    assert np.all(np.abs(d.u) <= 1.0)
    # Episode ids run 0, 1, 2, ... in order.
    assert d.episode[0] == 0 and np.all(np.diff(d.episode) >= 0) and np.all(np.diff(d.episode) <= 1)
    assert d.meta["episodes"] == d.episode[-1] + 1
    # Inside an episode the next row starts where this one ended.
    same = d.episode[1:] == d.episode[:-1]
    np.testing.assert_array_equal(d.x_next[:-1][same], d.x[1:][same])
    # Episode flags only at episode ends.
    ends = np.flatnonzero(d.episode[1:] != d.episode[:-1])
    done = d.terminated | d.truncated
    assert np.all(done[ends]) and not np.any(done[:-1][same])
    # Final states are real states, not zero-filled.
    assert np.all(np.any(d.x_next[ends] != 0.0, axis=1))


# ------------------------------------------------------------------------------ environments


def test_parking_fast_observation_equals_highway_env():
    """The numpy state and flags equal highway-env's own, step by step, over several episodes."""
    fast, official = ParkingAdapter(fast=True), ParkingAdapter(fast=False)
    policy = make_policy("goal", fast)
    rng = np.random.default_rng(0)
    steps = episodes = terminations = 0
    while steps < 300:
        seed = int(rng.integers(1000))
        xf, xo = fast.reset(seed), official.reset(seed)
        np.testing.assert_allclose(xf, xo, rtol=0, atol=1e-12)
        episodes += 1
        while True:
            # Mix goal-seeking and random actions so that crashes and successes both occur.
            u = policy(xf, rng) if rng.random() < 0.7 else rng.uniform(-1, 1, 4)
            xf, tf, rf = fast.step(u)
            xo, to, ro = official.step(u)
            # Same simulator state seen through both routes: numpy vs pandas observation.
            official_now = ParkingAdapter.official_state(fast.core.observation_type.observe())
            np.testing.assert_allclose(xf, official_now, rtol=0, atol=1e-12)
            np.testing.assert_allclose(xf, xo, rtol=0, atol=1e-12)
            assert (tf, rf) == (to, ro)
            assert fast.info["is_success"] == official.info["is_success"]
            steps += 1
            terminations += tf
            if tf or rf:
                break
    assert episodes >= 3 and terminations >= 2


def test_parking_state_layout_matches_highway_env_vehicles():
    env = ParkingAdapter()
    x = env.reset(seed=5)
    core = env.core
    car2 = core.controlled_vehicles[1]
    np.testing.assert_allclose(x[6:8] * 100, car2.position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(x[10:12], [np.cos(car2.heading), np.sin(car2.heading)], atol=1e-15)
    goal1 = core.controlled_vehicles[0].goal
    np.testing.assert_allclose(x[12:14] * 100, goal1.position, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(parking_observation(core), x)
    assert env.state_names == tuple(PARKING_NAMES) and env.control_names == tuple(PARKING_CONTROLS)


def test_unknown_env_and_policy_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="parking, reacher, reacher_v5"):
        collect("cartpole", 10, "random", 0, tmp_path / "a.npz", progress=False)
    with pytest.raises(ValueError, match="random, goal"):
        collect("reacher", 10, "greedy", 0, tmp_path / "a.npz", progress=False)
    assert not (tmp_path / "a.npz").exists()


# ------------------------------------------------------------------------------ collection


def test_parking_collection(parking_file):
    d = load(parking_file)
    assert len(d) == 300
    assert list(d.state_names) == PARKING_NAMES and list(d.control_names) == PARKING_CONTROLS
    _check_structure(d, 24, 4)
    m = d.meta
    assert (m["format"], m["version"]) == ("cartan-transitions", 1)
    assert (m["env"], m["env_id"]) == ("parking", "parking-v0")
    assert m["env_config"]["config"]["controlled_vehicles"] == 2 and m["policy"] == "goal"
    # The goal blocks are constant within an episode; headings are unit vectors.
    for e in np.unique(d.episode):
        goals = d.x[d.episode == e, 12:]
        assert np.all(goals == goals[0])
    np.testing.assert_allclose(np.hypot(d.x[:, 4], d.x[:, 5]), 1.0, atol=1e-12)
    # A finished episode replays exactly through highway-env's official step, its final
    # (terminal) state included.
    ended = np.flatnonzero(d.terminated | d.truncated)
    assert ended.size >= 1
    e = int(d.episode[ended[0]])
    replay = _replay("parking", d, e, fast=False)
    np.testing.assert_allclose(replay, d.x_next[d.episode == e], rtol=0, atol=1e-12)


def test_reacher_collections(reacher_file, tmp_path):
    d = load(reacher_file)
    assert len(d) == 300 and list(d.state_names) == [f"x{i}" for i in range(1, 12)]
    assert list(d.control_names) == ["u1", "u2"]
    _check_structure(d, 11, 2)
    assert d.meta["env_id"] == "Reacher-v4"
    # 50-step episodes, truncated by the time limit; z of fingertip - target is 0.
    assert d.meta["episodes"] == 6 and np.all(np.flatnonzero(d.truncated) == np.arange(49, 300, 50))
    assert np.all(d.x[:, 10] == 0.0)
    np.testing.assert_array_equal(_replay("reacher", d, 5), d.x_next[d.episode == 5])

    v5 = load(collect("reacher_v5", 120, "random", seed=1, path=tmp_path / "v5.npz", progress=False))
    _check_structure(v5, 10, 2)
    assert list(v5.state_names) == [f"x{i}" for i in range(1, 11)] and v5.meta["env_id"] == "Reacher-v5"


def test_same_seed_same_data_different_seed_different(tmp_path):
    for env_name, n in (("parking", 120), ("reacher", 150)):
        a = load(collect(env_name, n, "goal", 11, tmp_path / f"{env_name}_a.npz", progress=False))
        b = load(collect(env_name, n, "goal", 11, tmp_path / f"{env_name}_b.npz", progress=False))
        c = load(collect(env_name, n, "goal", 12, tmp_path / f"{env_name}_c.npz", progress=False))
        for k in ARRAYS:
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        assert not np.array_equal(a.x, c.x) and not np.array_equal(a.u, c.u)


def test_workers_give_the_same_data(tmp_path):
    one = load(collect("reacher", 220, "random", 4, tmp_path / "one.npz", progress=False))
    two = load(collect("reacher", 220, "random", 4, tmp_path / "two.npz", progress=False, workers=2))
    for k in ARRAYS:
        np.testing.assert_array_equal(getattr(one, k), getattr(two, k))
    assert one.meta == two.meta
    # The cut last episode: 220 = 4 * 50 + 20, its last row carries no end flag.
    assert one.meta["episodes"] == 5 and not (one.terminated[-1] or one.truncated[-1])


# ------------------------------------------------------------------------------ loading


def _rewrite(src, dst, meta_update=None, drop=None, replace=None):
    with np.load(src) as npz:
        contents = {k: npz[k] for k in npz.files}
    meta = json.loads(str(contents["meta"][()]))
    meta.update(meta_update or {})
    contents["meta"] = np.array(json.dumps(meta))
    for k in drop or ():
        del contents[k]
    contents.update(replace or {})
    np.savez(dst, **contents)
    return dst


def test_load_rejects_bad_files(reacher_file, tmp_path):
    bad = _rewrite(reacher_file, tmp_path / "v2.npz", {"version": 2})
    with pytest.raises(DataError, match=r"v2\.npz.*version is 2, expected 1"):
        load(bad)
    with pytest.raises(DataError, match="format is 'other'"):
        load(_rewrite(reacher_file, tmp_path / "fmt.npz", {"format": "other"}))
    with pytest.raises(DataError, match="missing arrays x_next"):
        load(_rewrite(reacher_file, tmp_path / "drop.npz", drop=["x_next"]))
    d = load(reacher_file)
    with pytest.raises(DataError, match=r"'u' has shape \(300, 3\), expected \(300, 2\)"):
        load(_rewrite(reacher_file, tmp_path / "shape.npz", replace={"u": np.zeros((300, 3))}))
    with pytest.raises(DataError, match="dtype"):
        load(_rewrite(reacher_file, tmp_path / "dtype.npz",
                      replace={"episode": d.episode.astype(np.int32)}))
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(DataError, match="junk.npz"):
        load(tmp_path / "junk.npz")
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "absent.npz")


def test_write_is_atomic_and_leaves_no_temporary(reacher_file):
    folder = reacher_file.parent
    assert [p.name for p in folder.iterdir()] == [reacher_file.name]


# ------------------------------------------------------------------------------ splitting


def test_split_by_episode(tmp_path):
    d = load(collect("reacher", 1000, "random", 0, tmp_path / "r.npz", progress=False))  # 20 episodes
    train, test = split_by_episode(d, 0.25, seed=1)
    assert train.dtype == test.dtype == np.int64
    assert set(d.episode[train]).isdisjoint(d.episode[test])
    np.testing.assert_array_equal(np.sort(np.concatenate([train, test])), np.arange(len(d)))
    assert len(np.unique(d.episode[test])) == 5
    again = split_by_episode(d, 0.25, seed=1)
    np.testing.assert_array_equal(again[0], train)
    np.testing.assert_array_equal(again[1], test)
    other = split_by_episode(d, 0.25, seed=2)
    assert not np.array_equal(other[1], test)
    with pytest.raises(ValueError):
        split_by_episode(d, 1.0, seed=0)


# ------------------------------------------------------------------------------ policies


def _final_distances(env_name, policy_name, episodes, steps, dist):
    env = make_env(env_name)
    policy = make_policy(policy_name, env)
    out = []
    for e in range(episodes):
        ep = run_episode(env, policy, seed=100, episode=e, max_steps=steps)
        out.append(dist(ep["x_next"][-1]))
    env.close()
    return np.array(out)


def test_goal_policy_brings_car1_closer_than_random():
    def car1_to_goal(x):
        return float(np.hypot(*((x[0:2] - x[12:14]) * PARKING_SCALES[:2])))

    goal = _final_distances("parking", "goal", 10, 40, car1_to_goal)
    rand = _final_distances("parking", "random", 10, 40, car1_to_goal)
    assert goal.mean() < rand.mean()


def test_goal_policy_brings_fingertip_closer_than_random():
    def fingertip_to_target(x):
        return float(np.hypot(x[8], x[9]))

    goal = _final_distances("reacher", "goal", 10, 50, fingertip_to_target)
    rand = _final_distances("reacher", "random", 10, 50, fingertip_to_target)
    assert goal.mean() < rand.mean()


def test_policies_use_only_the_given_generator():
    env = make_env("parking")
    x = env.reset(seed=0)
    for name in ("random", "goal"):
        policy = make_policy(name, env)
        np.random.seed(0)
        a = policy(x, np.random.default_rng(9))
        np.random.seed(1)
        b = policy(x, np.random.default_rng(9))
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, policy(x, np.random.default_rng(10)))


# ------------------------------------------------------------------ any gymnasium environment


def test_gym_environment_with_a_spec(tmp_path, monkeypatch):
    """gym:<ID> + spec: the spec's names, the environment's own box, the observation as state;
    the data replay through gymnasium directly, and workers give the same data."""
    import gymnasium as gym

    spec = str(Path(__file__).resolve().parents[1] / "specs/half_cheetah.yaml")
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working folder
    kwargs = {"exclude_current_positions_from_observation": False, "max_episode_steps": 100}
    options = {"spec": spec, "env_kwargs": kwargs}
    one = load(collect("gym:HalfCheetah-v5", 250, "random", 5, tmp_path / "one.npz",
                       progress=False, env_options=options))
    two = load(collect("gym:HalfCheetah-v5", 250, "random", 5, tmp_path / "two.npz",
                       progress=False, workers=2, env_options=options))
    _check_structure(one, 18, 6)
    for k in ARRAYS:
        np.testing.assert_array_equal(getattr(one, k), getattr(two, k))
    m = one.meta
    assert (m["env"], m["env_id"], m["episodes"]) == ("gym:HalfCheetah-v5", "HalfCheetah-v5", 3)
    assert one.state_names[:3] == ("rootx", "rootz", "rooty") and len(one.control_names) == 6
    assert m["env_config"]["env_kwargs"] == kwargs and len(m["env_config"]["spec_sha256"]) == 64
    assert np.flatnonzero(one.truncated).tolist() == [99, 199]  # the time limit of env_kwargs
    # replay episode 1 through gymnasium itself: the stored states are its observations
    env = gym.make("HalfCheetah-v5", **kwargs)
    rows = np.flatnonzero(one.episode == 1)
    rng = episode_generator(5, 1)
    obs, _ = env.reset(seed=int(rng.integers(0, 2**31 - 1)))
    np.testing.assert_array_equal(obs, one.x[rows[0]])
    for i in rows:
        obs = env.step(one.u[i])[0]
        np.testing.assert_array_equal(obs, one.x_next[i])
    env.close()


# ------------------------------------------------------------------------------ random policy


@pytest.mark.parametrize("env_name, n", [("parking", 200), ("reacher", 120), ("ant", 400)])
def test_random_policy_is_a_data_source_for_every_env(env_name, n, tmp_path):
    """The random policy collects for parking, reacher and ant: uniform controls inside the
    box, and episodes that end as each simulator says (parking: random driving crashes
    within about 50 steps, long before a time limit; reacher: 50-step time limit; ant: its
    200-step limit, or earlier when the torso leaves the healthy height range)."""
    d = load(collect(env_name, n, "random", 5, tmp_path / "r.npz", progress=False))
    env = make_env(env_name)
    _check_structure(d, env.state_dim, env.control_dim)
    assert d.meta["policy"] == "random" and d.reward is None
    # Uniform in [-1, 1]: mean near 0 and spread near 1/sqrt(3) in every component.
    assert np.all(np.abs(d.u.mean(axis=0)) < 0.2) and np.all(np.abs(d.u.std(axis=0) - 3**-0.5) < 0.1)
    ends = np.flatnonzero(d.terminated | d.truncated)
    lengths = np.diff(np.concatenate([[-1], ends]))
    assert ends.size >= 2
    if env_name == "parking":
        assert np.all(d.terminated[ends]) and lengths.max() < 200  # crashes, no time-outs
    elif env_name == "reacher":
        assert np.all(d.truncated[ends]) and np.all(lengths == 50)
    else:
        assert np.all(lengths <= 200)
        assert np.all(d.truncated[ends] == (lengths == 200))
        z = d.x_next[ends[d.terminated[ends]], 2]  # torso height where it ended early
        assert np.all((z < 0.2) | (z > 1.0))


def test_several_dataset_seeds_give_independent_files(tmp_path):
    names = {dataset_name("reacher", "random", 100, s) for s in (0, 1, 2)}
    assert names == {f"reacher_random_100_seed{s}.npz" for s in (0, 1, 2)}
    assert dataset_name("gym:Ant-v5", "sac", 10, 3) == "gym_Ant-v5_sac_10_seed3.npz"
    sets = [load(collect("reacher", 100, "random", s, tmp_path / dataset_name("reacher", "random",
                                                                             100, s),
                         progress=False)) for s in (0, 1, 2)]
    starts = [tuple(d.x[0]) for d in sets] + [tuple(d.x[50]) for d in sets]
    assert len(set(starts)) == 6  # no reset state shared between seeds or episodes
    assert [d.meta["seed"] for d in sets] == [0, 1, 2]


# ------------------------------------------------------------------------------ sac


SAC_N = 260  # 100 random warm-up steps, then 160 gradient steps


@pytest.fixture(scope="module")
def sac_run():
    pytest.importorskip("stable_baselines3")
    learner = make_learner("sac", make_env("reacher"))
    return learner, learner.collect(SAC_N, seed=7)


def test_sac_data_are_its_replay_buffer(sac_run):
    """Every transition the agent took, in order, is in the data set exactly as in its
    replay buffer; the states come from the simulator (a replay of the recorded actions
    from the seeded first reset gives them back)."""
    import gymnasium as gym

    learner, a = sac_run
    buf = learner.model.replay_buffer
    assert buf.pos == 0 and buf.full  # the buffer holds exactly SAC_N transitions
    np.testing.assert_array_equal(buf.observations[:, 0], a["x"])
    np.testing.assert_array_equal(buf.next_observations[:, 0], a["x_next"])
    np.testing.assert_allclose(buf.actions[:, 0], a["u"], rtol=0, atol=1e-6)  # float32 there
    np.testing.assert_allclose(buf.rewards[:, 0], a["reward"], rtol=1e-6)
    np.testing.assert_array_equal(buf.dones[:, 0].astype(bool), a["terminated"] | a["truncated"])
    np.testing.assert_array_equal(buf.timeouts[:, 0].astype(bool), a["truncated"] & ~a["terminated"])
    # Reacher: 50-step episodes; ids 0, 1, ...; the last one cut at SAC_N.
    assert np.all(np.flatnonzero(a["truncated"]) == np.arange(49, SAC_N, 50))
    np.testing.assert_array_equal(a["episode"], np.arange(SAC_N) // 50)
    # Replay episode 0 from its reset, seeded with the seed as stable-baselines3 does.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*Reacher-v4 is out of date.*")
        env = gym.make("Reacher-v4")
    x0, _ = env.reset(seed=7)
    np.testing.assert_array_equal(x0, a["x"][0])
    for t in range(50):
        obs, reward, *_ = env.step(a["u"][t].astype(np.float32))
        np.testing.assert_array_equal(obs, a["x_next"][t])
        assert reward == pytest.approx(a["reward"][t], abs=1e-12)
    env.close()


def test_sac_collection_is_reproducible_and_leaves_global_state(sac_run, tmp_path):
    import random

    import torch

    _, first = sac_run
    before = (random.getstate(), np.random.get_state()[1].copy(), torch.get_rng_state().clone(),
              torch.get_num_threads())
    path = collect("reacher", SAC_N, "sac", 7, tmp_path / "s.npz", progress=False)
    after = (random.getstate(), np.random.get_state()[1], torch.get_rng_state(),
             torch.get_num_threads())
    assert before[0] == after[0] and np.array_equal(before[1], after[1])
    assert torch.equal(before[2], after[2]) and before[3] == after[3]
    d = load(path)
    for k in ARRAYS + ("reward",):
        np.testing.assert_array_equal(getattr(d, k), first[k])
    _check_structure(d, 11, 2)
    m = d.meta
    assert m["policy"] == "sac" and m["seed"] == 7 and m["episodes"] == 6
    assert m["policy_config"]["hyperparameters"]["learning_starts"] == 100
    assert "stable-baselines3" in m["versions"]
    # A shorter collection with the same seed is the longer one's beginning (the buffer only
    # ever samples what it holds); another seed is another run.
    short = load(collect("reacher", 150, "sac", 7, tmp_path / "short.npz", progress=False))
    for k in ARRAYS + ("reward",):
        np.testing.assert_array_equal(getattr(short, k), first[k][:150])
    other = load(collect("reacher", 60, "sac", 8, tmp_path / "o.npz", progress=False))
    assert not np.array_equal(other.x[0], d.x[0])


def test_sac_refusals(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="needs an environment whose observation is its state"):
        collect("parking", 10, "sac", 0, tmp_path / "a.npz", progress=False)
    with pytest.raises(ValueError, match="unknown sac settings lr; valid: learning_rate"):
        collect("reacher", 10, "sac", 0, tmp_path / "a.npz", progress=False,
                policy_options={"lr": 1e-3})
    with pytest.raises(ValueError, match="'sac' is a learning data source"):
        make_policy("sac", make_env("reacher"))
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(CartanError) as err:
        collect("reacher", 10, "sac", 0, tmp_path / "a.npz", progress=False)
    assert str(err.value) == ('cartan: the sac data source needs stable-baselines3: '
                              'pip install "cartan[sac]"')
    assert not (tmp_path / "a.npz").exists()


def test_reward_array_is_optional_and_checked(reacher_file, tmp_path):
    assert load(reacher_file).reward is None  # files without rewards load as before
    n = len(load(reacher_file))
    good = _rewrite(reacher_file, tmp_path / "g.npz", replace={"reward": np.zeros(n)})
    np.testing.assert_array_equal(load(good).reward, np.zeros(n))
    bad = _rewrite(reacher_file, tmp_path / "b.npz", replace={"reward": np.zeros(n - 1)})
    with pytest.raises(DataError, match=r"array 'reward' has shape \(299,\)"):
        load(bad)
