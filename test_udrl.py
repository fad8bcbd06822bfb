"""The specification of udrl.py: each test states one behaviour in its name."""

import ast
import collections
import contextlib
import copy
import csv
import dataclasses
import errno
import faulthandler
import functools
import io
import json
import math
import os
import pickle
import random
import re
import runpy
import shutil
import signal
import subprocess
import sys
import time
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from filelock import FileLock
from sklearn.ensemble import (
    ExtraTreesClassifier,
    GradientBoostingClassifier,
    RandomForestClassifier,
)
from sklearn.tree import DecisionTreeClassifier
from sklearn.utils.estimator_checks import parametrize_with_checks

HERE = Path(__file__).parent
# The module under test, named in one place: a renamed copy is tested with UDRL_MODULE=udrl_mine pytest
MODULE = os.environ.get("UDRL_MODULE", "udrl")
udrl = __import__(MODULE)
UDRL_PY = Path(udrl.__file__)  # its file, for the tests that run it as a program
IMPORT = f"import {MODULE} as udrl"  # how a test's own interpreter imports it
TUTORIAL = pytest.mark.skipif(
    MODULE != "udrl" or not (HERE / "tutorial.ipynb").exists(), reason="the tutorial imports udrl, beside it"
)


def read(path: Path) -> str:
    """A text file that udrl wrote, or one of the project's: UTF-8, whatever the locale."""
    return path.read_text(encoding="utf-8")


def episode(rewards, actions=None, n_features=2):
    """A hand-made episode: state t is [t, t, ...], so a row's state tells its time step."""
    T = len(rewards)
    states = np.repeat(np.arange(T, dtype=np.float32)[:, None], n_features, axis=1)
    actions = np.arange(T) % 2 if actions is None else np.array(actions)
    return udrl.Episode(states, actions, np.array(rewards, dtype=float))


@pytest.fixture(scope="session", autouse=True)
def one_thread_per_process():
    """One BLAS and OpenMP thread in each test process, torch's too (udrl.limit_threads), as a grid's workers run: the
    parallel workers, one per core, and the programs they start do not fight over the cores."""
    with udrl.limit_threads():
        yield


# What several tests read is made once per test run. With parallel workers (pytest-xdist: one process per core),
# the first process to need it makes it in the run's temporary folder, which the workers share, while any other
# that needs it waits on a lock; from then on each process reads it there.
SHARED = []  # the run's shared temporary folder, once the session has started (shared_folder below)


@pytest.fixture(scope="session", autouse=True)
def shared_folder(tmp_path_factory, worker_id) -> Path:
    base = tmp_path_factory.getbasetemp()  # this process's; its parent is the run's, common to its workers
    SHARED[:] = [base if worker_id == "master" else base.parent]
    return SHARED[0]


def made_once(name: str, make) -> Path:
    """The run's shared file or folder `name`, made by make(path) by the first test process that asks for it."""
    path, made = SHARED[0] / name, SHARED[0] / f"{name}.made"
    with FileLock(SHARED[0] / f"{name}.lock"):
        if not made.exists():  # a make() that failed left no mark: the next one to ask tries again
            make(path)
            made.touch()
    return path


@functools.cache
def random_episodes(env_id: str, n: int, seed: int) -> tuple:
    """n episodes of random play, made once per test run (Acrobot's take seconds), kept as arrays (.npz)."""

    def make(path):
        rng = np.random.default_rng(seed)
        episodes, _ = udrl.collect_episodes(udrl.make_envs(env_id, n, rng), None, None, 1.0, rng)
        columns = ("states", "actions", "rewards")
        np.savez(path, **{f"{k}.{c}": getattr(e, c) for k, e in enumerate(episodes) for c in columns})

    with np.load(made_once(f"random-{env_id}-{n}-seed{seed}.npz", make)) as arrays:
        return tuple(udrl.Episode(*(arrays[f"{k}.{c}"] for c in ("states", "actions", "rewards"))) for k in range(n))


def random_buffer(env_id="CartPole-v0", n=60, seed=0):
    """A new replay buffer holding n episodes of random play."""
    buffer = udrl.ReplayBuffer(700)
    for e in random_episodes(env_id, n, seed):
        buffer.add(e)
    return buffer


def tiny(**changes):
    """Settings for a run of a few seconds."""
    values = dict(env="CartPole-v0", iterations=2, episodes_per_iter=4, warm_up=10, eval_episodes=5, nn_steps=5)
    values.update(changes)
    return udrl.Settings(**values)


# Flags for a run of a few seconds on the command line (smaller than tiny's)
TINY_FLAGS = ["--iterations", "2", "--episodes-per-iter", "3", "--warm-up", "8", "--eval-episodes", "3"]


def run_main(*args):
    """The command line run in this process, as `python udrl.py ARGS` would run it but without
    starting an interpreter (a second each): its exit status, stdout and stderr. A traceback, or
    a usage mistake that ends in SystemExit instead of main's status, would be an exception here
    and fail the test."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(HERE), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = udrl.main(list(args))
    return subprocess.CompletedProcess(args, status, out.getvalue(), err.getvalue())


# --- Made once per test run, for the tests that read them (see made_once) ------------------


@pytest.fixture(scope="session")
def trained_cartpole():
    """rf after 30 iterations on CartPole-v0 (seed 3), with its 50-episode evaluation. Trained and evaluated once per
    test run (see made_once), saved, and loaded by each process that needs it, which gives the same agent."""

    def make(folder):
        agent = udrl.train(udrl.Agent(udrl.Settings(env="CartPole-v0", iterations=30, eval_episodes=50, seed=3)))
        returns = udrl.evaluate(agent, udrl.evaluation_command(agent), 50, seed=4)
        folder.mkdir(exist_ok=True)  # from a make() that failed, maybe
        udrl.save_agent(agent, folder / "agent.zip")
        (folder / "returns.json").write_text(json.dumps(returns.tolist()), encoding="utf-8")

    folder = made_once("trained_cartpole", make)
    return udrl.load_agent(folder / "agent.zip"), np.array(json.loads(read(folder / "returns.json")))


@pytest.fixture(scope="session")
def trained():
    """trained(**changes): udrl.train(udrl.Agent(tiny(**changes))), with the learners as udrl registers them, trained
    once per test process for each settings; each test gets a copy of its own, to change as it likes."""
    agents = {}

    def agent(**changes) -> udrl.Agent:
        settings = tiny(**changes)
        if repr(settings) not in agents:
            agents[repr(settings)] = udrl.train(udrl.Agent(settings))
        return copy.deepcopy(agents[repr(settings)])

    return agent


# What a student registers, at run time, before a grid: a homework learner as a tuple, and a built-in name registered
# again (knn as a 1-NN). The grid below runs them beside rf in worker processes, for three tests further on.
WORKER_GRID = ["rf", "knn", "homework"]


def register_homework_learners(monkeypatch) -> None:
    from sklearn.neighbors import KNeighborsClassifier

    monkeypatch.setitem(udrl.LEARNERS, "homework", (HomeworkTree, "homework"))  # as the README registers one
    monkeypatch.setitem(udrl.LEARNERS, "knn", (functools.partial(KNeighborsClassifier, n_neighbors=1), "1-NN"))


@pytest.fixture(scope="session")
def worker_grid() -> Path:
    """The folder of a grid of WORKER_GRID on CartPole-v0, seeds 1 and 2, tiny(iterations=2), run by 2 worker
    processes (jobs=2) with the homework learners registered. Run once per test run; a test that resumes it, copies it.
    """

    def make(out):
        with pytest.MonkeyPatch.context() as monkeypatch:
            register_homework_learners(monkeypatch)
            udrl.run_grid(tiny(iterations=2), ["CartPole-v0"], WORKER_GRID, [1, 2], out, jobs=2, quiet=True)

    return made_once("worker_grid", make)


EXPLAINED_RUN = ["--env", "CartPole-v0", *TINY_FLAGS, "--explain", "--rules", "1"]  # every file a run writes


@pytest.fixture(scope="session")
def explained_run() -> Path:
    """The folder that `udrl.py EXPLAINED_RUN --out DIR` writes, run here once per test run; a test that adds to it
    copies it."""

    def make(out):
        assert run_main(*EXPLAINED_RUN, "--out", str(out)).returncode == 0

    return made_once("explained_run", make)


@pytest.fixture(scope="session")
def lab_grid_reference():
    """LAB_GRID's folder as a grid run here writes it, one run at a time and uninterrupted: what a
    grid on a cluster, or one killed and started again, must match. Run once per test run (see
    made_once); a test asks for it at its end (request.getfixturevalue), when another test may
    have run it already."""

    def make(out):
        assert run_main(*LAB_GRID, "--out", str(out), "--quiet").returncode == 0

    return made_once("lab_grid_reference", make)


# --- The slowest test first ----------------------------------------------------------------
# Each parallel worker starts at the head of its share of the tests and, its share done, takes tests from the tail of
# another's: started first, the longest test (the tutorial's smoke run) ends while the other worker still has tests.


@TUTORIAL
def test_the_tutorial_runs_top_to_bottom_with_a_quick_budget(monkeypatch):
    import nbclient
    import nbformat

    monkeypatch.setenv("UDRL_TUTORIAL_QUICK", "1")  # the kernel inherits it: tiny budgets
    notebook = nbformat.read(HERE / "tutorial.ipynb", as_version=4)
    nbclient.NotebookClient(
        notebook, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}
    ).execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs)
    assert "f(s0, 2, 1), f(s0, 1, 1), f(s0, 1, 2), f(s1, -1, 1) = a1, a2, a1, a3" in text
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 9
    assert sum("image/gif" in o.get("data", {}) for o in outputs) == 1  # watch it decide
    assert [int(n) for n in re.findall(r"\(exercise (\d+): \w+\)", text)] == list(range(1, 11))  # every solution ran


# --- 1. Settings -------------------------------------------------------------------------


def test_default_settings_are_the_papers_protocol():
    s = udrl.Settings()
    assert (s.iterations, s.episodes_per_iter, s.buffer_size, s.last_few) == (500, 15, 700, 75)
    assert (s.epsilon, s.return_scale, s.horizon_scale, s.eval_episodes) == (0.2, 0.02, 0.02, 100)
    assert (s.warm_up, s.exploration) == (None, None)  # the learner's own, filled in by resolved
    assert (udrl.resolved(s).warm_up, udrl.resolved(s).exploration) == (50, "epsilon")
    nn = udrl.resolved(udrl.Settings(learner="NN"))
    assert (nn.learner, nn.warm_up, nn.exploration) == ("nn", 260, "sample")
    assert udrl.resolved(udrl.Settings(learner="nn", exploration="epsilon", warm_up=7)).exploration == "epsilon"
    assert udrl.resolved(udrl.Settings(learner="nn", warm_up=7)).warm_up == 7
    assert s.commands == "episode" and s.acting == "fast"


def test_resolved_returns_a_copy_and_check_changes_nothing():
    s = udrl.Settings(learner="XGBoost")
    assert s.check() is s and s.learner == "XGBoost"
    assert udrl.resolved(s).learner == "gb" and s.learner == "XGBoost" and s.warm_up is None


# --- 2. The replay buffer ----------------------------------------------------------------


def test_buffer_keeps_the_highest_return_episodes_not_the_most_recent():
    buffer = udrl.ReplayBuffer(capacity=3)
    for total in [5, 1, 9, 3, 7, 2]:
        buffer.add(episode([total]))
    assert [e.total_return for e in buffer.episodes] == [9, 7, 5]


def test_buffer_best_k_are_the_k_highest_returns_best_first():
    buffer = udrl.ReplayBuffer(capacity=10)
    for total in [4, 8, 6, 2]:
        buffer.add(episode([total, 0]))
    assert [e.total_return for e in buffer.best(2)] == [8, 6]


# --- 3. SampleCommands -------------------------------------------------------------------


def test_sample_commands_horizon_is_mean_length_and_return_uniform_in_mean_to_mean_plus_std():
    buffer = udrl.ReplayBuffer(capacity=10)
    for rewards in ([1] * 10, [1] * 20, [1] * 30, [-5] * 2):  # returns 10, 20, 30, -10
        buffer.add(episode(rewards))
    d_r, d_h = udrl.sample_commands(buffer, 3, 4000, np.random.default_rng(0))
    mean, std = 20.0, np.std([10, 20, 30])  # the 3 best; the short bad episode is left out
    assert d_r.shape == d_h.shape == (4000,) and np.all(d_h == 20.0)
    assert d_r.min() >= mean and d_r.max() <= mean + std
    assert d_r.mean() == pytest.approx(mean + std / 2, abs=0.2)


def test_shared_commands_are_one_draw_repeated_and_the_draws_are_those_of_one_per_episode():
    buffer = udrl.ReplayBuffer(capacity=10)
    for rewards in ([1] * 10, [1] * 20, [1] * 30):
        buffer.add(episode(rewards))
    d_r, _ = udrl.sample_commands(buffer, 3, 5, np.random.default_rng(0), shared=True)
    assert d_r.tolist() == [d_r[0]] * 5
    each, _ = udrl.sample_commands(buffer, 3, 5, np.random.default_rng(0))
    assert each[0] == d_r[0] and len(set(each.tolist())) == 5


# --- 4. Train: segments and the table ----------------------------------------------------


def test_trailing_segment_rows_run_from_a_random_step_to_the_end():
    e = episode([1.0, 2.0, 3.0, 4.0], actions=[3, 2, 1, 0])
    rng = np.random.default_rng(0)
    rows = {}
    for _ in range(200):
        state, d_r, d_h, action = udrl.trailing_segment(e, rng)
        rows[int(state[0])] = (d_r, d_h, action)
    assert rows == {0: (10.0, 4, 3), 1: (9.0, 3, 2), 2: (7.0, 2, 1), 3: (4.0, 1, 0)}


def test_all_segments_of_the_toy_mdp_are_the_papers_table_1():
    # Figure 1: s0 -a1 (r=2)-> s1 -a3 (r=-1)-> s3, and s0 -a2 (r=1)-> s2. States one-hot.
    s = np.eye(4, dtype=np.float32)
    first = udrl.Episode(s[[0, 1]], np.array([1, 3]), np.array([2.0, -1.0]))
    second = udrl.Episode(s[[0]], np.array([2]), np.array([1.0]))
    rows = [(int(np.argmax(st)), d_r, d_h, a) for e in (first, second) for st, d_r, d_h, a in udrl.all_segments(e)]
    assert sorted(rows) == sorted([(0, 2.0, 1, 1), (0, 1.0, 1, 2), (0, 1.0, 2, 1), (1, -1.0, 1, 3)])


def test_behaviour_table_scales_the_command_columns():
    X, y = udrl.behaviour_table([udrl.Segment(np.array([0.5, -0.5]), 100.0, 50, 1)], (0.02, 0.02))
    assert X.tolist() == [[0.5, -0.5, 2.0, 1.0]]
    assert y.tolist() == [1]


def test_training_table_has_one_trailing_row_per_buffered_episode():
    episodes = [episode([1] * n) for n in (3, 5, 8)]
    X, y = udrl.training_table(episodes, (0.02, 0.02), np.random.default_rng(0))
    assert X.shape == (3, 4) and y.shape == (3,)
    # each row's horizon (unscaled) fits inside its own episode and its return equals it
    assert np.all(X[:, 3] / 0.02 <= [3, 5, 8])
    assert np.allclose(X[:, 2], X[:, 3])


# --- 5. CollectEpisode -------------------------------------------------------------------


class CommandRecorder:
    """A behaviour function that always pushes right and records the commands it was given."""

    classes_ = np.array([0, 1])

    def __init__(self):
        self.commands = []

    def predict_proba(self, X):
        self.commands.append(X[:, -2:] / 0.02)
        return np.tile([0.0, 1.0], (len(X), 1))


def test_acting_subtracts_each_reward_from_d_r_and_floors_d_h_at_one():
    recorder = CommandRecorder()
    rng = np.random.default_rng(0)
    envs = udrl.make_envs("CartPole-v0", 1, rng)
    (e,), steps = udrl.collect_episodes(envs, recorder, udrl.one_command((5.0, 3.0), 1), 0.0, rng, scales=(0.02, 0.02))
    seen = np.array([c[0] for c in recorder.commands])
    T = len(e)
    assert steps == T > 4
    assert np.allclose(seen[:, 0], 5.0 - np.arange(T))  # CartPole pays 1 per step
    assert np.allclose(seen[:, 1], np.maximum(3.0 - np.arange(T), 1.0))
    assert np.all(e.actions == 1)


class ReusedArrayEnv(gym.Env):
    """Returns the SAME observation array every step, overwritten in place; truncates at 6."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.obs = np.zeros(2, dtype=np.float32)
        return self.obs, {}

    def step(self, action):
        self.t += 1
        self.obs[:] = self.t
        return self.obs, 1.0, False, self.t == 6, {}


def test_stored_states_are_copies_not_views_of_the_environments_array():
    rng = np.random.default_rng(0)
    (e,), _ = udrl.collect_episodes([ReusedArrayEnv()], None, None, 1.0, rng)
    assert e.states[:, 0].tolist() == [0, 1, 2, 3, 4, 5]


def test_an_episode_ends_when_truncated_and_lockstep_episodes_keep_their_own_lengths():
    rng = np.random.default_rng(0)
    envs = [ReusedArrayEnv(), *udrl.make_envs("CartPole-v0", 2, rng)]
    episodes, steps = udrl.collect_episodes(envs, None, None, 1.0, rng)
    assert len(episodes[0]) == 6
    assert steps == sum(len(e) for e in episodes)
    assert all(e.total_return == len(e) for e in episodes)


def test_discrete_observations_are_one_hot():
    space = gym.spaces.Discrete(4)
    assert udrl.encode_state(space, 2).tolist() == [0, 0, 1, 0]


def test_greedy_actions_map_probability_columns_through_classes_when_an_action_is_absent():
    X = np.array([[0.0], [0.1], [1.0], [1.1]])
    y = np.array([0, 0, 2, 2])  # action 1 never seen: predict_proba has 2 columns, for 0 and 2
    model = RandomForestClassifier(random_state=0).fit(X, y)
    assert udrl.greedy_actions(model, np.array([[1.05], [0.05]])).tolist() == [2, 0]


class FixedPolicy:
    """A behaviour function that has seen actions 0 and 2 only and gives them 0.7 and 0.3."""

    classes_ = np.array([0, 2])

    def predict_proba(self, X):
        return np.tile([0.7, 0.3], (len(X), 1))


def test_sampled_actions_follow_the_probabilities_and_map_columns_through_classes():
    drawn = udrl.sampled_actions(FixedPolicy(), np.zeros((30_000, 1)), np.random.default_rng(0))
    assert set(drawn.tolist()) == {0, 2}
    assert abs(np.mean(drawn == 0) - 0.7) < 0.01
    assert udrl.greedy_actions(FixedPolicy(), np.zeros((3, 1))).tolist() == [0, 0, 0]


# --- 6. The learner registry -------------------------------------------------------------


@pytest.mark.parametrize("name", list(udrl.LEARNERS))
def test_every_learner_fits_on_a_udrl_table_and_acts_with_a_valid_action(name):
    buffer = random_buffer("Acrobot-v1", n=40)
    settings = udrl.Settings(env="Acrobot-v1", learner=name, nn_steps=3)
    rng = np.random.default_rng(0)
    model = udrl.new_learner(name, 3, 0)
    if udrl.Learner(*udrl.LEARNERS[name]).incremental:
        model = udrl.minibatch_steps(model, buffer.episodes, 3, 256, settings.scales, rng)
    else:
        model = udrl.fit_table(model, *udrl.training_table(buffer.episodes, settings.scales, rng))
    X, _ = udrl.training_table(buffer.episodes, settings.scales, rng)
    actions = udrl.greedy_actions(udrl.acting_policy(model), X)
    assert actions.shape == (40,) and set(actions) <= {0, 1, 2}
    assert model.predict_proba(X).sum(axis=1) == pytest.approx(np.ones(40))


@pytest.mark.parametrize("name", ["gb", "rf", "knn"])
def test_a_table_with_a_single_action_still_gives_a_behaviour_function(name):
    buffer = udrl.ReplayBuffer(10)
    for n in (3, 4):
        buffer.add(episode([1] * n, actions=[1] * n))
    X, y = udrl.training_table(buffer.episodes, (0.02, 0.02), np.random.default_rng(0))
    model = udrl.fit_table(udrl.new_learner(name, 2, 0), X, y)
    assert udrl.greedy_actions(model, np.zeros((2, 4))).tolist() == [1, 1]


def test_the_network_carries_its_weights_over_from_one_fit_to_the_next():
    buffer = random_buffer(n=30)
    model = udrl.new_learner("nn", 2, 0)
    udrl.minibatch_steps(model, buffer.episodes, 2, 256, (0.02, 0.02), np.random.default_rng(0))
    net, weights = model.net_, model.net_.head[0].weight.detach().clone()
    udrl.minibatch_steps(model, buffer.episodes, 2, 256, (0.02, 0.02), np.random.default_rng(1))
    assert model.net_ is net and model.optimizer_.state_dict()["state"][0]["step"] == 4  # 2 + 2 steps
    assert not np.allclose(weights, model.net_.head[0].weight.detach())


def test_xgboost_is_an_alias_of_gradient_boosting_and_unknown_learners_are_refused():
    assert udrl.learner_name("XGBoost") == "gb"
    with pytest.raises(udrl.UdrlError, match="accepted: nn, rf, et, adaboost, gb, knn, adaboost-samme"):
        udrl.learner_name("svm")


# --- Fast inference for forests ----------------------------------------------------------


ENSEMBLES = [RandomForestClassifier, ExtraTreesClassifier, udrl.samme_adaboost, udrl.SAMMERAdaBoost]


@pytest.mark.parametrize("ensemble", ENSEMBLES)
@pytest.mark.parametrize("n_classes", [2, 3, 4])
def test_flat_ensemble_probabilities_equal_scikit_learns_on_random_data(ensemble, n_classes):
    rng = np.random.default_rng(n_classes)
    X, y = rng.normal(size=(300, 6)), rng.integers(n_classes, size=300)
    model = ensemble().set_params(n_estimators=30, random_state=0).fit(X, y)
    queries = rng.normal(size=(500, 6)) * 1.5
    fast = udrl.acting_policy(model)
    assert isinstance(fast, udrl.FlatForest)
    np.testing.assert_array_equal(fast.predict_proba(queries), model.predict_proba(queries))


@pytest.mark.parametrize("env_id", ["CartPole-v0", "Acrobot-v1", "LunarLander-v3"])
@pytest.mark.parametrize("ensemble", ENSEMBLES)
def test_flat_ensemble_probabilities_equal_scikit_learns_on_udrl_tables(env_id, ensemble):
    buffer = random_buffer(env_id, n=40)
    X, y = udrl.training_table(buffer.episodes, (0.02, 0.02), np.random.default_rng(0))
    model = ensemble().set_params(random_state=0).fit(X, y)
    fast = udrl.acting_policy(model)
    assert len(fast.classes_) == {"CartPole-v0": 2, "Acrobot-v1": 3, "LunarLander-v3": 4}[env_id]
    queries, _ = udrl.training_table(
        random_buffer(env_id, n=40, seed=1).episodes, (0.02, 0.02), np.random.default_rng(1)
    )
    np.testing.assert_array_equal(fast.predict_proba(queries), model.predict_proba(queries))


def test_flat_forest_handles_trees_that_are_a_single_leaf():
    X, y = np.zeros((20, 3)), np.array([0, 1, 1, 2] * 5)  # nothing to split on
    model = RandomForestClassifier(n_estimators=10, random_state=0).fit(X, y)
    fast = udrl.FlatForest(model)
    assert fast.max_depth_ == 0
    np.testing.assert_array_equal(fast.predict_proba(np.ones((3, 3))), model.predict_proba(np.ones((3, 3))))


def test_flat_adaboost_handles_boosting_that_stopped_early():
    X = np.array([[0.0], [1.0], [2.0], [3.0]])
    model = udrl.samme_adaboost().set_params(random_state=0).fit(X, [0, 0, 1, 1])  # one stump is perfect: it stops
    assert len(model.estimators_) == 1
    queries = np.array([[0.5], [2.5], [1.5]])
    np.testing.assert_array_equal(udrl.FlatAdaBoost(model).predict_proba(queries), model.predict_proba(queries))


def samme_r_data():
    rng = np.random.default_rng(0)
    X, noise, queries = rng.normal(size=(200, 5)), rng.normal(size=200), rng.normal(size=(6, 5))
    return X, noise, queries


def test_samme_r_probabilities_equal_scikit_learn_1_5_2s_adaboost():
    """The expected values were printed by scikit-learn 1.5.2, installed beside numpy 2.4.6 in
    a scratch environment (pip install numpy==2.4.6 scipy==1.17.1 joblib threadpoolctl, then
    pip install --no-deps scikit-learn==1.5.2), by building the same X, noise and queries as
    samme_r_data and printing, for each y,
    AdaBoostClassifier(algorithm="SAMME.R", random_state=0).fit(X, y).predict_proba(queries), and
    its decision_function(queries): for two classes one column, as scikit-learn's classifiers have."""
    X, noise, queries = samme_r_data()
    two = (X[:, 0] + 0.5 * noise > 0).astype(int)
    three = np.argmax(X[:, :3] + 0.5 * noise[:, None], axis=1)
    expected = {
        "two": [
            [0.6815502684113182, 0.31844973158868184],
            [0.693795801538388, 0.30620419846161195],
            [0.530439023645399, 0.469560976354601],
            [0.5041010385058741, 0.495898961494126],
            [0.7202317736459617, 0.2797682263540383],
            [0.5405446325680273, 0.4594553674319727],
        ],
        "three": [
            [0.029753206409170632, 0.39729518160261545, 0.5729516119882139],
            [0.0385993575190522, 0.14331040270662238, 0.8180902397743254],
            [0.19670912222677053, 0.304944764333555, 0.49834611343967455],
            [0.14484277278222663, 0.3968425040371824, 0.45831472318059097],
            [0.07039134287389832, 0.19947949724280506, 0.7301291598832966],
            [0.13256743038577856, 0.26079440260507325, 0.6066381670091482],
        ],
    }
    decision = {
        "two": [
            -0.7609053758926035,
            -0.8179254884863181,
            -0.12190684485234868,
            -0.01640452189639921,
            -0.9456115706875294,
            -0.1625354059371026,
        ],
        "three": [
            [-3.699737994640353, 1.4837472658537325, 2.2159907287866187],
            [-2.910342873799372, -0.286788285086484, 3.1971311588858553],
            [-0.9119822005738747, -0.03517308257823211, 0.9471552831521063],
            [-1.4398652975953832, 0.5759160188624004, 0.8639492787329821],
            [-2.253861560034826, -0.17057920948561212, 2.424440769520436],
            [-1.4649880207758965, -0.11170613503554307, 1.5766941558114385],
        ],
    }
    for name, y in (("two", two), ("three", three)):
        model = udrl.SAMMERAdaBoost(random_state=0).fit(X, y)
        assert len(model.estimators_) == 50
        np.testing.assert_allclose(model.predict_proba(queries), expected[name], rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.decision_function(queries), decision[name], rtol=0, atol=1e-12)


def test_samme_r_stops_at_a_perfect_stump_and_its_flat_version_agrees():
    X = np.array([[0.0], [1.0], [2.0], [3.0]])
    model = udrl.SAMMERAdaBoost(random_state=0).fit(X, [0, 0, 1, 1])
    assert len(model.estimators_) == 1
    queries = np.array([[0.5], [2.5], [1.5]])
    assert model.predict(queries).tolist() == [0, 1, 0]
    np.testing.assert_allclose(
        udrl.acting_policy(model).predict_proba(queries), model.predict_proba(queries), atol=1e-15
    )


# --- 7. The training loop, 8. evaluation, 9. saving --------------------------------------


def strip_times(history):
    return [{k: v for k, v in row.items() if k != "seconds"} for row in history]


@pytest.mark.parametrize("name", ["rf", "nn"])
def test_the_same_seed_gives_an_identical_curve_and_evaluation(name):
    agents = [udrl.train(udrl.Agent(tiny(learner=name, seed=7))) for _ in range(2)]
    assert strip_times(agents[0].history) == strip_times(agents[1].history)
    seed = udrl.evaluation_seed(agents[0].settings)  # as run_one evaluates them
    runs = [udrl.evaluate(agent, udrl.evaluation_command(agent), 5, seed).tolist() for agent in agents]
    assert runs[0] == runs[1]


@pytest.mark.parametrize("name", ["rf", "et", "adaboost", "adaboost-samme", "nn"])
def test_acting_with_the_fitted_model_itself_gives_the_same_curve_as_the_faster_policy(name, trained):
    fast = trained(learner=name)
    itself = udrl.train(udrl.Agent(tiny(learner=name, acting="model")))
    assert type(fast.policy) is not type(fast.model) and itself.policy is itself.model
    assert strip_times(fast.history) == strip_times(itself.history)
    assert fast.episode_commands == itself.episode_commands


def test_a_learner_outside_the_papers_six_keeps_scikit_learns_check_of_its_parameters(monkeypatch):
    monkeypatch.setitem(udrl.LEARNERS, "tiny-forest", (lambda: RandomForestClassifier(n_estimators=-3), "a mistake"))
    with pytest.raises(ValueError, match="'n_estimators' parameter of RandomForestClassifier must be"):
        udrl.train(udrl.Agent(tiny(learner="tiny-forest")))


def test_an_episode_is_found_in_the_buffer_by_identity_not_by_its_arrays():
    buffer = udrl.ReplayBuffer(5)
    kept, twin = episode([1.0, 2.0]), episode([1.0, 2.0])
    buffer.add(kept)
    assert kept in buffer.episodes and twin not in buffer.episodes


def test_different_seeds_give_different_curves():
    a, b = (udrl.train(udrl.Agent(tiny(seed=seed))) for seed in (1, 2))
    assert strip_times(a.history) != strip_times(b.history)


def test_history_records_one_row_per_iteration_with_growing_step_counts():
    agent = udrl.train(udrl.Agent(tiny(iterations=3)))
    assert [row["iteration"] for row in agent.history] == [1, 2, 3]
    steps = [row["env_steps"] for row in agent.history]
    assert steps == sorted(steps) and steps[0] > 10 * 8  # 10 warm-up episodes of >= 8 steps
    assert agent.env_steps == steps[-1]


def test_each_exploratory_episode_gets_its_own_return_and_all_share_the_horizon(trained):
    agent = trained(iterations=2)
    assert len(agent.episode_commands) == 2 * 4  # iterations x episodes_per_iter
    for row, start in zip(agent.history, (0, 4), strict=True):
        d_r = [c[0] for c in agent.episode_commands[start : start + 4]]
        assert len(set(d_r)) == 4 and {c[1] for c in agent.episode_commands[start : start + 4]} == {
            row["desired_horizon"]
        }
        assert row["desired_return"] == pytest.approx(np.mean(d_r))  # curve.csv keeps their mean


def test_with_commands_iteration_one_command_is_shared_by_an_iterations_episodes():
    agent = udrl.train(udrl.Agent(tiny(iterations=2, commands="iteration")))
    for row, start in zip(agent.history, (0, 4), strict=True):
        assert agent.episode_commands[start : start + 4] == [(row["desired_return"], row["desired_horizon"])] * 4


def test_evaluation_command_is_max_steps_for_cartpole_and_the_given_command_overrides_every_rule():
    assert udrl.evaluation_command(udrl.Agent(udrl.Settings(env="CartPole-v0"))) == (200.0, 200.0)
    assert udrl.evaluation_command(udrl.Agent(udrl.Settings(env="CartPole-v1"))) == (500.0, 500.0)
    agent = udrl.Agent(udrl.Settings(env="Acrobot-v1", eval_command=(1.0, 2.0)))
    agent.episode_commands = [(-80.0, 82.0)] * 15
    assert udrl.evaluation_command(agent) == (1.0, 2.0)


def test_the_script_rule_takes_the_most_common_cut_d_r_and_d_h_apart_over_the_last_100_iterations():
    agent = udrl.Agent(udrl.Settings(env="Acrobot-v1", episodes_per_iter=2))
    agent.episode_commands = [(-300.0, 300.0)] * 10  # older than the last 100 iterations (200 episodes)
    agent.episode_commands += [(-79.9, 82.7), (-79.2, 90.0)] * 40 + [(-75.5, 82.1)] * 60 + [(-60.0, 70.0)] * 60
    # d_r cut toward zero: -79 (80 times) beats -75 and -60 (60 each); d_h: 82 (100 times)
    assert udrl.evaluation_command(agent) == (-79.0, 82.0)
    agent.settings.eval_rule = "text"  # the joint mode of the last 100 episodes, rounded
    assert udrl.evaluation_command(agent) == (-60.0, 70.0)


def test_the_text_rule_takes_the_most_common_rounded_command_of_the_last_100_episodes():
    agent = udrl.Agent(udrl.Settings(env="Acrobot-v1", episodes_per_iter=15, eval_rule="text"))
    commands = [(-300.2, 290.0), (-80.4, 81.6), (-79.6, 82.4), (-90.0, 95.0), (-100.0, 90.0)]
    agent.episode_commands = [command for command in commands for _ in range(15)]  # 15 episodes each
    # the last 100 episodes are the last 7 iterations' worth: (-80, 82) twice, the others once
    assert udrl.evaluation_command(agent) == (-80.0, 82.0)


def test_small_rewards_are_cut_to_two_significant_digits_so_the_command_is_one_the_agent_saw():
    assert udrl.cut(np.array([-79.9, 82.7, 199.99, 10.0])).tolist() == [-79.0, 82.0, 199.0, 10.0]
    assert udrl.cut(np.array([0.38, 0.049, 7.25, -2.57, 0.0])).tolist() == [0.38, 0.049, 7.2, -2.5, 0.0]
    agent = udrl.Agent(udrl.Settings(env="FrozenLake-v1", episodes_per_iter=1))
    agent.episode_commands = [(0.38, 6.4), (0.386, 6.4), (0.71, 6.4)]  # whole numbers would make every d_r 0
    assert udrl.evaluation_command(agent) == (0.38, 6.4)


def test_cross_evaluation_plays_every_agent_with_every_command_and_repeats_each_runs_own_evaluation():
    agents = [
        udrl.train(udrl.Agent(tiny(env="Acrobot-v1", seed=seed, eval_episodes=3, max_steps=60))) for seed in (5, 6)
    ]
    commands = {agent.settings.seed: udrl.evaluation_command(agent) for agent in agents}
    pairs = [pair for agent in agents for pair in udrl.cross_pairs(agent, commands)]
    assert [(p["agent_seed"], p["command_seed"]) for p in pairs] == [(5, 5), (5, 6), (6, 5), (6, 6)]
    for agent in agents:
        own = next(p for p in pairs if p["agent_seed"] == p["command_seed"] == agent.settings.seed)
        assert own["command"] == list(udrl.evaluation_command(agent))
        assert own["returns"] == udrl.evaluate(agent, own["command"], 3, agent.settings.seed + 1).tolist()


def test_the_authors_selection_picks_the_pair_with_the_best_composite_score():
    pairs = [
        {"agent_seed": 1, "returns": [-100.0, -100.0, -100.0]},  # 0.5*900 + 0.1*900 + 1 + 1 = 542
        {"agent_seed": 2, "returns": [-60.0, -80.0, -700.0]},  # median -80, mean -280: 460 + 72 + ...
        {"agent_seed": 3, "returns": [-200.0, -210.0, -220.0]},
    ]
    assert udrl.authors_score(pairs[0]["returns"]) == pytest.approx(542.0)
    assert max(pairs, key=lambda pair: udrl.authors_score(pair["returns"]))["agent_seed"] == 1  # as summary_row picks
    assert udrl.authors_score([10.0, 10.0]) == pytest.approx(0.5 * 10 + 0.1 * 10 + 2)  # s = 0: median not negative


def test_a_saved_agent_loads_and_evaluates_exactly_as_before(tmp_path, trained):
    agent = trained()
    udrl.save_agent(agent, str(tmp_path / "agent.zip"))  # a path as a str or a Path
    loaded = udrl.load_agent(str(tmp_path / "agent.zip"))
    assert loaded.settings == agent.settings
    before = udrl.evaluate(agent, (200, 200), 5, seed=3)
    assert udrl.evaluate(loaded, (200, 200), 5, seed=3).tolist() == before.tolist()


def predict_only(name: str):
    """A learner without predict_proba, as a student may register one."""
    from sklearn.linear_model import RidgeClassifier
    from sklearn.svm import LinearSVC

    return {"ridge": RidgeClassifier, "linear-svc": LinearSVC}[name]


@pytest.mark.parametrize("name", [*udrl.LEARNERS, "ridge", "linear-svc"])
def test_every_learners_agent_is_data_and_loads_refit_to_exactly_its_saved_f_plays_sweeps_and_distils(
    name, tmp_path, monkeypatch, trained
):
    if name in ("ridge", "linear-svc"):
        monkeypatch.setitem(udrl.LEARNERS, name, (predict_only(name), "predict-only"))
        agent = udrl.train(udrl.Agent(tiny(learner=name, iterations=2)))
    else:
        agent = trained(learner=name, iterations=2)
    udrl.save_agent(agent, tmp_path / "agent.zip")
    loaded = udrl.load_agent(tmp_path / "agent.zip")
    names = zipfile.ZipFile(tmp_path / "agent.zip").namelist()
    buffer = [f"buffer/{n}.npy" for n in ("lengths", "states", "actions", "rewards")]
    f = ["network/head.6.weight.npy"] if name == "nn" else ["table/X.npy", "table/y.npy"]
    assert names[0] == "agent.json" and set(buffer + f) <= set(names) and all(n.endswith(".npy") for n in names[1:])
    unseen = np.random.default_rng(7).normal(size=(200, 6)) * [1, 2, 0.2, 2, 4, 4]  # states and commands, none seen
    act = (lambda m: m.predict_proba(unseen)) if hasattr(agent.model, "predict_proba") else lambda m: m.predict(unseen)
    assert type(loaded.model) is type(agent.model) and np.array_equal(act(loaded.model), act(agent.model))
    assert (loaded.settings, loaded.history, loaded.episode_commands) == (
        agent.settings,
        agent.history,
        agent.episode_commands,
    )
    assert [e.total_return for e in loaded.buffer.episodes] == [e.total_return for e in agent.buffer.episodes]
    assert loaded.buffer.episodes[0].states.dtype == np.float32 and loaded.buffer.episodes[0].actions.dtype == np.int64
    command = udrl.evaluation_command(agent)
    assert udrl.evaluate(loaded, command, 5, seed=3).tolist() == udrl.evaluate(agent, command, 5, seed=3).tolist()
    if name in ("rf", "nn", "ridge"):
        assert udrl.command_sweep(loaded, [20, 60], [20, 60], 3) == udrl.command_sweep(agent, [20, 60], [20, 60], 3)
        trees = [udrl.distill(a, depth=2, rounds=2, episodes_per_round=4) for a in (agent, loaded)]
        assert udrl.merged_rules(trees[0]) == udrl.merged_rules(trees[1])


def test_a_file_holds_no_pickle_and_is_read_without_one(tmp_path, monkeypatch, trained):
    udrl.save_agent(trained(iterations=1), tmp_path / "agent.zip")
    for name, data in members((tmp_path / "agent.zip").read_bytes()).items():
        if name.endswith(".npy"):
            assert np.load(io.BytesIO(data), allow_pickle=False).dtype.kind in "fiu"
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: pytest.fail("unpickled"))
    monkeypatch.setattr(pickle, "load", lambda *a, **k: pytest.fail("unpickled"))
    udrl.load_agent(tmp_path / "agent.zip")


class HomeworkTree(DecisionTreeClassifier):
    """A student's own learner, registered at run time in the student's script and in the grader's."""


def test_a_students_own_learner_grades_with_no_flag_once_the_grader_registers_it_and_without_is_one_line(
    tmp_path, monkeypatch
):
    monkeypatch.setitem(udrl.LEARNERS, "tree6", (functools.partial(HomeworkTree, max_depth=6), "a depth-6 tree"))
    agent = udrl.train(udrl.Agent(tiny(learner="tree6")))
    udrl.save_agent(agent, tmp_path / "agent.zip")
    graded = run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "3")
    assert graded.returncode == 0 and "CartPole-v0 / tree6 / seed 42: evaluation" in graded.stdout
    loaded = udrl.load_agent(tmp_path / "agent.zip")
    assert type(loaded.model) is HomeworkTree and loaded.model.max_depth == 6
    monkeypatch.delitem(udrl.LEARNERS, "tree6")  # a grader who has not registered it
    refused = run_main("--load", str(tmp_path / "agent.zip"))
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1
    assert "its learner 'tree6' is not registered here: register it by that name" in refused.stderr


def test_predict_only_learners_agents_complete_an_acrobot_grids_cross_evaluation(tmp_path, monkeypatch):
    monkeypatch.setitem(udrl.LEARNERS, "ridge", (predict_only("ridge"), "ridge"))
    base = tiny(env="Acrobot-v1", learner="ridge", iterations=2, eval_episodes=2, max_steps=40)
    udrl.run_grid(base, ["Acrobot-v1"], ["ridge"], [1, 2], tmp_path, jobs=1, quiet=True)
    assert len(json.loads(read(tmp_path / "Acrobot-v1" / "ridge" / "cross.json"))["pairs"]) == 4
    with open(tmp_path / "summary.csv", newline="", encoding="utf-8") as f:
        assert [(row["env"], row["learner"]) for row in csv.DictReader(f)] == [("Acrobot-v1", "ridge")]


def test_an_edited_copy_of_udrl_runs_itself_alone_in_its_folder_its_grid_workers_too(tmp_path, monkeypatch):
    import importlib.util

    source, default = read(UDRL_PY), 'iterations: int = setting(500, "'
    assert default in source, f"{UDRL_PY.name}'s --iterations default is not 500: this test edits that one line"
    edited = source.replace(default, 'iterations: int = setting(2, "')
    (tmp_path / "udrl_mine.py").write_text(edited, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("udrl_mine", tmp_path / "udrl_mine.py")  # its help, read here
    mine = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "udrl_mine", mine)
    spec.loader.exec_module(mine)
    assert "'500 training episodes' (default: 2)" in " ".join(mine.build_parser().format_help().split())
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    flags = ["--learner", "rf", "knn", *TINY_FLAGS[2:], "--jobs", "2", "--out", "grid", "--quiet"]
    run = [sys.executable, "udrl_mine.py", *flags]  # the program, run alone in its folder
    done = subprocess.run(run, capture_output=True, encoding="utf-8", cwd=tmp_path, env=env, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    curves = sorted(tmp_path.glob("grid/CartPole-v0/*/seed42/curve.csv"))
    assert [len(read(p).splitlines()) for p in curves] == [3, 3]  # the copy's default: 2 iterations
    assert not (tmp_path / "udrl.py").exists() and "import udrl" not in edited


def test_a_folder_of_agents_is_graded_one_line_each_a_table_and_grades_csv_and_a_bad_file_stops_none(tmp_path):
    folder = tmp_path / "submissions"
    (folder / "bob").mkdir(parents=True)
    for name in ("rf", "knn", "gb"):
        (folder / f"{name}.zip").write_bytes(real_agent(name))
    (folder / "bob" / "agent.zip").write_bytes(real_agent("nn"))
    (folder / "broken.zip").write_bytes(real_agent("rf")[:3000])
    (folder / "notes.zip").write_bytes(b"print('hello')\n")
    (folder / "old.zip").write_bytes(zipped({"agent.json": b'{"format": "udrl-agent-3"}', "model.skops": b"x"}))
    done = run_main("--load", str(folder), "--eval-episodes", "3", "--out", str(tmp_path / "grades"))
    lines = done.stdout.splitlines()
    assert done.returncode == 2 and len(lines) == 7 + 2 + 7, done.stdout
    assert lines[0] == f"{folder / 'bob' / 'agent.zip'}: CartPole-v0 nn: " + lines[0].split(" nn: ")[1]
    assert sum("refused" not in line and "error" not in line for line in lines[:7]) == 4
    assert "(format 3); make it again with the command that made it" in done.stdout
    with open(tmp_path / "grades" / "grades.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 7 and [bool(r["refused"]) for r in rows].count(True) == 3
    alone = run_main("--load", str(folder / "rf.zip"), "--eval-episodes", "3", "--out", str(tmp_path / "rf"))
    graded = next(r for r in rows if r["file"].endswith("rf.zip"))
    assert alone.returncode == 0 and float(graded["eval_mean"]) == round(read_result(tmp_path / "rf")["eval_mean"], 2)
    assert graded["eval_command"] == "200 200" and graded["eval_seed"] == "43"


@pytest.mark.skipif(sys.platform != "linux", reason="a file name of bytes that are not UTF-8: Linux's file systems")
def test_a_folder_graded_into_grades_csv_writes_a_file_named_in_control_codes_or_not_utf_8_escaped(tmp_path):
    folder = tmp_path / "submissions"
    folder.mkdir()
    names = [os.fsdecode(b"bob\xff.zip"), "eve\x1b]0;pwned\x07\x1b[2J.zip"]  # an escape code: a terminal's title
    for name in names:
        (folder / name).write_bytes(real_agent("knn"))
    done = run_main("--load", str(folder), "--eval-episodes", "1", "--out", str(tmp_path / "grades"))
    with open(tmp_path / "grades" / "grades.csv", newline="", encoding="utf-8") as f:
        files = [Path(row["file"]).name for row in csv.DictReader(f)]
    assert done.returncode == 0 and files == ["bob\\udcff.zip", "eve\\x1b]0;pwned\\x07\\x1b[2J.zip"]
    assert os.listdir(tmp_path / "grades") == ["grades.csv"]  # no temporary left beside it


def read_result(folder: Path) -> dict:
    return json.loads(read(folder / "result.json"))


# A grader's view: an agent.zip from someone else is hostile. Each crafted file below is made from a
# real one by changing one thing, as an attacker who knows the format would; each must end in one
# line and exit 2, nothing imported, run, crashed or hung.


@functools.cache
def real_agent(learner: str, env: str = "CartPole-v0") -> bytes:
    """A small agent.zip of this learner, as bytes: what the crafted files start from (made once per test run)."""

    def make(path):
        path.write_bytes(
            udrl.agent_bytes(udrl.train(udrl.Agent(tiny(learner=learner, env=env, iterations=2, max_steps=60))))
        )

    return made_once(f"real-{learner}-{env}.zip", make).read_bytes()


def members(zip_bytes: bytes) -> dict:
    with zipfile.ZipFile(io.BytesIO(zip_bytes)) as z:
        return {name: z.read(name) for name in z.namelist()}


def zipped(entries, method=zipfile.ZIP_DEFLATED) -> bytes:
    """A zip of (name, data) pairs (names may repeat) or of a {name: data} dict."""
    packed = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(packed, "w", method) as z:
        warnings.simplefilter("ignore", UserWarning)  # "Duplicate name"
        for name, data in entries.items() if isinstance(entries, dict) else entries:
            if data is not None:  # None: the member left out
                z.writestr(name, data)
    return packed.getvalue()


def with_meta(edit):
    """An attack that changes agent.json: edit(meta) changes it in place, or returns what replaces it."""

    def attack(real: bytes) -> bytes:
        files = members(real)
        meta = json.loads(files["agent.json"])
        changed = edit(meta)
        return zipped({**files, "agent.json": json.dumps(meta if changed is None else changed)})

    return attack


def npy(array, allow_pickle=False) -> bytes:
    out = io.BytesIO()
    np.save(out, array, allow_pickle=allow_pickle)
    return out.getvalue()


def with_array(name, change):
    """An attack on one array member: change(array) edits it in place or returns what replaces it."""

    def attack(real: bytes) -> bytes:
        files = members(real)
        array = np.load(io.BytesIO(files[name]), allow_pickle=False)
        changed = change(array)
        return zipped({**files, name: npy(array if changed is None else changed, allow_pickle=True)})

    return attack


def setting(name, value):
    return with_meta(lambda meta: meta["settings"].__setitem__(name, value))


def claimed(real: bytes, name="table/X.npy", shape=b"(4000000000000, 6)") -> bytes:
    """An array whose header claims 4e12 rows more than the bytes after it hold."""
    files = members(real)
    array = files[name]
    end = array.index(b"\n")  # the header, padded with spaces to its length
    header = re.sub(rb"\(\d+, \d+\)", shape, array[:end])
    files[name] = header[:end] + array[end:]  # as long as it was: the padding gives way
    return zipped(files)


def corrupt_member(real: bytes, name="buffer/states.npy") -> bytes:
    """Bytes flipped in the middle of a member's compressed data, the zip's directory intact."""
    data = bytearray(real)
    with zipfile.ZipFile(io.BytesIO(real)) as z:
        info = z.getinfo(name)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + info.compress_size // 2
    data[start : start + 64] = bytes(b ^ 0xFF for b in data[start : start + 64])
    return bytes(data)


def encrypted(real: bytes) -> bytes:
    """The first member flagged as encrypted, in its local header and in the central directory."""
    data = bytearray(real)
    with zipfile.ZipFile(io.BytesIO(real)) as z:
        info = z.infolist()[0]
    data[info.header_offset + 6] |= 1
    central = data.rfind(b"PK\x01\x02", 0, len(data))
    while central > 0 and int.from_bytes(data[central + 42 : central + 46], "little") != info.header_offset:
        central = data.rfind(b"PK\x01\x02", 0, central)
    data[central + 8] |= 1
    return bytes(data)


def bomb(real: bytes) -> bytes:
    """buffer/states.npy inflating to 256 MiB of zeros while its header in the zip says 300 bytes."""
    import zlib

    files = members(real)
    packed = zlib.compressobj(1, zlib.DEFLATED, -15)  # fastest: 1.2 MB for 256 MiB
    body = b"".join(packed.compress(bytes(1 << 20)) for _ in range(1 << 8)) + packed.flush()
    info = zipfile.ZipInfo("buffer/states.npy")
    info.compress_type, info.file_size, info.compress_size, info.CRC = zipfile.ZIP_DEFLATED, 300, len(body), 0
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            if name != "buffer/states.npy":
                z.writestr(name, data)
        info.header_offset = z.start_dir
        z.fp.write(info.FileHeader(False) + body)  # by hand: zipfile would write the true size
        z.start_dir = z.fp.tell()
        z.filelist.append(info)
        z.NameToInfo[info.filename] = info
    return out.getvalue()


def a_link(real: bytes) -> bytes:
    """The table's X as a member whose mode says it is a symbolic link (to /etc/passwd, as unzip would make it)."""
    files, out = members(real), io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            info = zipfile.ZipInfo(name)
            if name == "table/X.npy":
                info.external_attr, data = (0o120777 << 16), b"/etc/passwd"
            z.writestr(info, data)
    return out.getvalue()


def one_step_episodes(real: bytes, n: int) -> bytes:
    """A buffer of n one-step episodes in a few kB: each an object of udrl's once loaded."""
    buffer = {"lengths": np.ones(n, np.uint8), "states": np.zeros((n, 4), np.float16), "actions": np.zeros(n, np.uint8)}
    buffer["rewards"] = np.zeros(n, np.float16)
    return zipped({**members(real), **{f"buffer/{k}.npy": npy(v) for k, v in buffer.items()}})


def many_members(real: bytes) -> bytes:
    return zipped({**members(real), **{f"network/w{k}.npy": b"" for k in range(40)}}, zipfile.ZIP_STORED)


CRAFTED = {  # name: (the learner whose file it starts from, the attack, what the one line says)
    "malformed JSON": ("knn", lambda real: zipped(members(real) | {"agent.json": b'{"format": '}), "is not JSON"),
    "NaN in a curve row": ("knn", with_meta(lambda m: m["history"][0].update(return_mean=math.nan)), "is not JSON"),
    "a seed of 4,300 digits": ("knn", with_meta(lambda m: m.update(env_steps=int("9" * 4300))), "is not JSON"),
    "an integer of 400 digits": ("knn", setting("seed", int("9" * 400)), "is not JSON"),
    "seed true": ("knn", setting("seed", True), "its settings are not a run's"),
    "agent.json as a list": ("knn", with_meta(lambda meta: [meta]), "is not a saved udrl agent of this version"),
    "agent.json without seconds": ("knn", with_meta(lambda meta: meta.pop("seconds") and None), "does not hold"),
    "a setting too many": ("knn", setting("unexpected", 1), "does not hold what save_agent writes"),
    "a curve row of strings": ("knn", with_meta(lambda m: m["history"][0].update(return_mean="a")), "wrong kind"),
    "an agent.json of 5 MB": (
        "knn",
        with_meta(lambda m: m["commands"].extend([[1.5, 2.5]] * 420_000)),
        "agent.json to an eighth (--max-agent-mb)",
    ),
    "a command too few": ("knn", with_meta(lambda m: m["commands"].pop() and None), "wrong kind or out of range"),
    "a version forging a report": (
        "knn",
        with_meta(lambda m: m["versions"].update({"scikit-learn": "1\x1b[2K\revaluation 200.00 +- 0.00"})),
        "wrong kind or out of range",
    ),
    "a random_state of -1": ("knn", with_meta(lambda m: m["refit"].update(random_state=-1)), "out of range"),
    "an env that imports its module": (
        "rf",
        with_meta(lambda meta: meta["settings"].update(env="notes:CartPole-v0", max_steps=200)),
        "its environment 'notes:CartPole-v0' is not one Gymnasium has registered",
    ),
    "an env whose module needs jax": ("knn", setting("env", "phys2d/CartPole-v0"), "cannot be made here"),
    "a learner named with escapes": ("knn", setting("learner", "\x1b[2K\rrf"), "\\x1b[2K\\rrf' is not registered here"),
    "a learner unknown here": ("knn", setting("learner", "mystery"), "its learner 'mystery' is not registered here"),
    "a knn labelled nn": ("knn", setting("learner", "nn"), "no behaviour function that udrl can rebuild"),
    "a return scale of 1e308": ("knn", setting("return_scale", 1e308), "its settings are not a run's"),
    "a string for epsilon": ("knn", setting("epsilon", "0.2"), "its settings are not a run's"),
    "a command of three numbers": ("knn", setting("eval_command", [1, 2, 3]), "its settings are not a run's"),
    "no table": ("knn", lambda real: zipped(members(real) | {"table/X.npy": None}), "table/X.npy is missing"),
    "a table of 5 inputs": ("rf", with_array("table/X.npy", lambda a: a[:, :5]), "table/X.npy is missing, or not"),
    "a table of integers": ("rf", with_array("table/X.npy", lambda a: a.astype(np.int64)), "table/X.npy is missing"),
    "a table of objects": ("rf", with_array("table/X.npy", lambda a: a.astype(object)), "table/X.npy is missing"),
    "a table with NaN": (
        "rf",
        with_array("table/X.npy", lambda a: a.__setitem__((0, 0), np.nan)),
        "its table is not a refit's",
    ),
    "a table with inf": (
        "gb",
        with_array("table/X.npy", lambda a: a.__setitem__((0, 4), np.inf)),
        "its table is not a refit's",
    ),
    "a label outside the actions": (
        "rf",
        with_array("table/y.npy", lambda a: a.__setitem__(0, 7)),
        "its table is not a refit's",
    ),
    "a table of more rows than episodes": (
        "rf",
        lambda real: with_array("table/y.npy", lambda a: np.tile(a, 100))(
            with_array("table/X.npy", lambda a: np.tile(a, (100, 1)))(real)
        ),
        "its table is not a refit's",
    ),
    "all segments and a table of 10,001 rows, minutes to refit": (
        "rf",
        lambda real: with_array("table/y.npy", lambda a: np.resize(a, 10_001))(
            with_array("table/X.npy", lambda a: np.resize(a, (10_001, a.shape[1])))(setting("segments", "all")(real))
        ),
        "its table is not a refit's (10001 rows, at most 10000; 2 actions)",  # REFIT_ROWS
    ),
    "a table header claiming 4e12 rows": ("rf", claimed, "table/X.npy is missing, or not"),
    "more episodes than the buffer holds": (
        "rf",
        with_meta(lambda m: m["settings"].update(buffer_size=3, last_few=3)),
        "more episodes, or longer ones",
    ),
    "a buffer of longer episodes than max_steps": ("rf", setting("max_steps", 5), "more episodes, or longer ones"),
    "lengths that wrap around int64": (
        "rf",
        with_array("buffer/lengths.npy", lambda a: np.full(len(a), 2**62, dtype=np.int64)),
        "more episodes, or longer ones",
    ),
    "action 7 in the buffer": ("rf", with_array("buffer/actions.npy", lambda a: a + 7), "states, actions or rewards"),
    "rewards of 1e308": ("knn", with_array("buffer/rewards.npy", lambda a: a * 1e308), "states, actions or rewards"),
    "complex rewards": ("knn", with_array("buffer/rewards.npy", lambda a: a + 1j), "buffer/rewards.npy is missing"),
    "no rewards": ("rf", lambda real: zipped(members(real) | {"buffer/rewards.npy": None}), "rewards.npy is missing"),
    "200,000 one-step episodes": (
        "knn",
        lambda real: with_meta(lambda m: m["settings"].update(buffer_size=200_000))(one_step_episodes(real, 200_000)),
        "its buffer holds more episodes, or longer ones, than its settings allow",
    ),
    "a table without its buffer": (
        "rf",
        lambda real: zipped({k: v for k, v in members(real).items() if not k.startswith("buffer/")}),
        "it holds a refit's table but not the buffer it was drawn from",
    ),
    "commands of 1e300": (
        "knn",
        with_meta(lambda m: m.update(commands=[[1e300, 1e300]] * len(m["commands"]))),
        "wrong kind or out of range",
    ),
    "a k-NN of 3 rows": (
        "knn",
        lambda real: with_array("table/y.npy", lambda a: np.array([0, 1, 0]))(
            with_array("table/X.npy", lambda a: a[:3])(real)
        ),
        "its learner cannot be fitted on its table (ValueError",
    ),
    "a weight of the wrong shape": (
        "nn",
        with_array("network/head.6.weight.npy", lambda a: np.zeros((3, 7), np.float32)),
        "head.6.weight.npy is missing, or not",
    ),
    "a NaN weight": ("nn", with_array("network/head.6.bias.npy", lambda a: a * np.nan), "its network is malformed"),
    "nn with 4e6 inputs": ("nn", with_meta(lambda m: m["network"].update(n_features_in=4 * 10**6)), "network"),
    "a weight too many": (
        "nn",
        lambda real: zipped({**members(real), "network/x.npy": npy(np.zeros(2))}),
        "network",
    ),
    "two agent.json": (
        "knn",
        lambda real: zipped([("agent.json", members(real)["agent.json"]), *members(real).items()]),
        "names a member twice",
    ),
    "an extra member": ("knn", lambda real: zipped({**members(real), "notes.py": b"print(1)"}), "members are not"),
    "40 members": ("knn", many_members, "its zip directory is longer than an agent file's"),
    "a member that is a link": ("rf", a_link, "table/X.npy is a link"),
    "a bzip2 member": ("knn", lambda real: zipped(members(real), zipfile.ZIP_BZIP2), "compressed as udrl does not"),
    "an LZMA member": ("knn", lambda real: zipped(members(real), zipfile.ZIP_LZMA), "compressed as udrl does not"),
    "an encrypted member": ("knn", encrypted, "is encrypted or compressed as udrl does not"),
    "a corrupt compressed member": ("rf", corrupt_member, "it is a damaged zip"),
    "a member inflating to 256 MiB": ("rf", bomb, "it is a damaged zip"),
    "a script in front": ("knn", lambda real: b"#!/bin/sh\nrm -rf ~\n" + real, "is not a saved udrl agent"),
    "a pickle in front": ("knn", lambda real: pickle.dumps(os.system) + real, "is a pickle"),
    "a format-3 file": (
        "knn",
        lambda real: zipped({"agent.json": b'{"format": "udrl-agent-3"}', "buffer.npz": b"", "model.skops": b""}),
        "it was written by an older udrl (format 3); make it again with the command that made it",
    ),
}


@pytest.mark.parametrize("name", list(CRAFTED))
def test_a_crafted_agent_file_is_refused_in_one_line_before_any_of_it_is_used(name, tmp_path, monkeypatch):
    learner, attack, said = CRAFTED[name]
    for module in ("notes", "jax"):  # a student's own modules beside the submission
        (tmp_path / f"{module}.py").write_text(f"open({str(tmp_path / 'RAN')!r}, 'w').close()\n", encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))  # a student's notes.py beside the submission
    (tmp_path / "agent.zip").write_bytes(attack(real_agent(learner)))
    done = run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "2")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and said in done.stderr, done.stderr
    assert done.stderr.startswith(f"udrl.py: error: --load: {tmp_path / 'agent.zip'}") and not done.stdout
    assert not (tmp_path / "RAN").exists() and "\x1b" not in done.stderr  # nothing the file names is imported


def test_a_file_saved_with_another_scikit_learn_loads_with_one_note_that_its_refit_may_differ(tmp_path, capsys):
    (tmp_path / "agent.zip").write_bytes(
        with_meta(lambda m: m["versions"].update({"scikit-learn": "0.24.2"}))(real_agent("rf"))
    )
    udrl.load_agent(tmp_path / "agent.zip")
    said = capsys.readouterr().err
    assert said.count("\n") == 1 and "was saved with scikit-learn 0.24.2" in said and "may differ" in said
    udrl.load_agent(tmp_path / "agent.zip", quiet=True)
    assert capsys.readouterr().err == ""


def test_a_pickle_inside_a_member_is_refused_and_nothing_in_it_runs(tmp_path):
    marker = tmp_path / "MARKER"
    calls = functools.partial(os.system, f"touch {marker}")  # what loading a crafted file would do
    for member in ("table/X.npy", "buffer/states.npy", "agent.json"):
        data = npy(np.array([calls], dtype=object), True) if member.endswith("npy") else pickle.dumps(calls)
        (tmp_path / "agent.zip").write_bytes(zipped({**members(real_agent("rf")), member: data}))
        done = run_main("--load", str(tmp_path / "agent.zip"))
        assert done.returncode == 2 and done.stderr.count("\n") == 1 and not marker.exists(), done.stderr
    (tmp_path / "old.pkl").write_bytes(pickle.dumps(calls))  # an older udrl's agent.pkl, or one made to look so
    done = run_main("--load", str(tmp_path / "old.pkl"))
    assert done.returncode == 2 and not marker.exists() and "is a pickle" in done.stderr
    assert "the same seed makes the same agent" in done.stderr


def test_a_folder_a_device_a_fifo_and_a_file_past_the_limit_are_one_line_each_without_being_read(tmp_path):
    (tmp_path / "agent.zip").write_bytes(real_agent("rf"))
    paths = [tmp_path / "agent.zip", "/dev/zero"]
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "fifo.zip")  # opened for reading, it would wait for a writer forever
        paths.append(tmp_path / "fifo.zip")
    for path, said in zip(paths, ["larger than 0.001 MB", *["it is not a file"] * 2], strict=False):
        done = run_main("--load", str(path), "--max-agent-mb", "0.001")
        assert done.returncode == 2 and done.stderr.count("\n") == 1 and said in done.stderr, done.stderr
    with pytest.raises(udrl.UdrlError, match="it is not a file"):
        udrl.load_agent(tmp_path)
    (tmp_path / "empty").mkdir()
    assert "no agent files (*.zip) in" in run_main("--load", str(tmp_path / "empty")).stderr


def test_an_evaluation_command_from_the_file_must_be_one_its_buffer_backs_or_the_graders(tmp_path):
    real = real_agent("knn", "Acrobot-v1")
    (tmp_path / "real.zip").write_bytes(real)
    assert run_main("--load", str(tmp_path / "real.zip"), "--eval-episodes", "1").returncode == 0
    for command, said in (([1e6, 50.0], "do not back"), ([-30.0, 1e9], "do not back"), (None, "no training commands")):
        empty = dict(history=[], commands=[]) if command is None else dict(commands=[command] * len(json_of(real)[1]))
        interrupted = (
            {"warm_up": 50} if command is None else {}
        )  # stopped before its first iteration: 50 warm-up episodes
        craft = with_meta(lambda m, e=empty, w=interrupted: m.update(e) or m["settings"].update(w))
        (tmp_path / "agent.zip").write_bytes(craft(real))
        done = run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "1")
        assert done.returncode == 2 and said in done.stderr and "--eval-command R H" in done.stderr, done.stderr
        fixed = run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "1", "--eval-command", "-50", "60")
        assert fixed.returncode == 0 and "command d_r=-50, d_h=60" in fixed.stdout


def json_of(real: bytes) -> tuple:
    meta = json.loads(members(real)["agent.json"])
    return meta, meta["commands"]


def test_the_graders_out_folder_is_written_through_fresh_files_never_through_links_it_holds(tmp_path):
    (tmp_path / "agent.zip").write_bytes(real_agent("rf"))
    outside = tmp_path / "grades.csv"
    outside.write_text("the grader's own\n", encoding="utf-8")
    (tmp_path / "result.json.tmp").symlink_to(outside)  # placed beside the submission
    done = run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "2", "--out", str(tmp_path))
    assert done.returncode == 0 and read(outside) == "the grader's own\n" and read_result(tmp_path)["eval_mean"] > 0
    (tmp_path / "agent.zip").write_bytes(b"PK\x03\x04 not really")  # a failed load leaves no result.json of before
    assert run_main("--load", str(tmp_path / "agent.zip"), "--out", str(tmp_path)).returncode == 2
    assert not (tmp_path / "result.json").exists() and read(outside) == "the grader's own\n"


def test_the_grade_is_the_graders_seed_command_episodes_and_time_limit_not_the_files(tmp_path):
    crafted = with_meta(lambda m: m["settings"].update(eval_command=[1.0, 1.0], eval_episodes=1, seed=7))
    (tmp_path / "agent.zip").write_bytes(crafted(real_agent("rf")))  # trained with max_steps 60
    for flags, seed in (((), 43), (("--seed", "5"), 6)):
        done = run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "4", *flags, "--out", str(tmp_path))
        result = read_result(tmp_path)
        assert done.returncode == 0 and f"(episodes seeded {seed}; trained with seed 7)" in done.stdout
        assert result["eval_command"] == [200.0, 200.0] and len(result["eval_returns"]) == 4  # CartPole's, the grader's
        agent = udrl.load_agent(tmp_path / "agent.zip")  # with the file's max_steps, 60
        agent.settings = dataclasses.replace(agent.settings, max_steps=None)  # the env's own time limit
        assert (
            result["eval_seed"] == seed
            and result["eval_returns"] == udrl.evaluate(agent, (200.0, 200.0), 4, seed).tolist()
        )


def damaged_copies(real: bytes, seed: str, cases: int, inside: int):
    """`cases` copies of the zip `real` damaged as a whole, then `inside` with one member damaged and zipped again,
    drawn from random.Random(seed): a deterministic count of cases (the same every run), not as many as fit a time."""
    rng = random.Random(seed)
    with zipfile.ZipFile(io.BytesIO(real)) as z:
        files = {name: z.read(name) for name in z.namelist()}
    for case in range(cases + inside):
        kind = case % 2 if case < cases else 2 + case % 2
        if kind == 0:  # the file cut short
            data = real[: rng.randrange(len(real))]
        elif kind == 1:  # bytes of the file flipped
            data = bytearray(real)
            for _ in range(rng.choice((1, 1, 8))):
                data[rng.randrange(len(data))] ^= rng.randrange(1, 256)
        else:  # a member's bytes flipped, cut or swapped for another's, then zipped again
            name, other = rng.choice(list(files)), rng.choice(list(files))
            member = bytearray(files[name])
            if kind == 2:
                for _ in range(rng.choice((1, 4))):
                    member[rng.randrange(len(member))] ^= rng.randrange(1, 256)
            else:
                member = files[other] if rng.random() < 0.5 else member[: rng.randrange(len(member) + 1)]
            packed = io.BytesIO()
            with zipfile.ZipFile(packed, "w", zipfile.ZIP_DEFLATED) as z:
                for n, d in files.items():
                    z.writestr(n, bytes(member) if n == name else d)
            data = packed.getvalue()
        yield bytes(data)


def test_a_few_hundred_damaged_copies_of_each_learners_file_end_in_a_refusal_or_a_working_agent(tmp_path):
    outcomes, path = collections.Counter(), tmp_path / "fuzzed.zip"
    for learner in udrl.PAPER_LEARNERS:
        for case, data in enumerate(damaged_copies(real_agent(learner), f"real-{learner}.zip", 40, 20)):
            path.write_bytes(data)
            faulthandler.dump_traceback_later(30, exit=True)  # a hang ends the test process, with where it was
            try:
                agent = udrl.load_agent(path, quiet=True)
            except udrl.UdrlError as e:
                assert "\n" not in str(e) and "\x1b" not in str(e), (learner, case, str(e))
                outcomes["refused"] += 1
            except Exception as e:
                raise AssertionError(f"{learner}'s damaged copy {case}: {type(e).__name__}, not a refusal") from e
            else:
                udrl.evaluate(agent, (200.0, 200.0), 1, 0)  # what loaded, acts
                outcomes["loaded"] += 1
            finally:
                faulthandler.cancel_dump_traceback_later()
    assert outcomes["refused"] + outcomes["loaded"] == 6 * 60 and outcomes["refused"] > 6 * 40, outcomes


# PyTorch made unavailable, as on a machine without its wheel: `import torch` fails as it would there
NO_TORCH = (
    "import sys\nclass NoTorch:\n    def find_spec(self, name, path=None, target=None):\n"
    "        if name.split('.')[0] == 'torch': raise ModuleNotFoundError(f'No module named {name!r}')\n"
    "sys.meta_path.insert(0, NoTorch())"
)


def test_without_pytorch_every_learner_but_nn_runs_and_nn_is_one_line_saying_what_to_install(tmp_path):
    """As on a machine with no PyTorch wheel (an Intel Mac with Python 3.13): torch made
    unavailable, udrl imports, trains rf, writes, loads and distils it, runs a grid of knn and
    explains; --learner nn and --load of a network are one line each that name what to install."""
    run = ["--env", "CartPole-v0", *TINY_FLAGS, "--out", str(tmp_path / "rf"), "--explain", "--rules", "1"]
    grid = ["--env", "Acrobot-v1", "--learner", "knn", "--seeds", "2", *TINY_FLAGS, "--max-steps", "30"]
    (tmp_path / "nn.zip").write_bytes(real_agent("nn"))
    loads = [["--load", str(tmp_path / "rf" / "agent.zip"), "--rules", "1"], ["--load", str(tmp_path / "nn.zip")]]
    runs = [run, [*grid, "--out", str(tmp_path / "grid")], loads[0], ["--learner", "nn", *TINY_FLAGS], loads[1]]
    code = f"{NO_TORCH}; {IMPORT}; print([udrl.main(a) for a in {runs!r}])"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, encoding="utf-8", cwd=HERE, timeout=120)
    assert done.stdout.strip().splitlines()[-1] == "[0, 0, 0, 2, 2]", (done.stdout[-500:], done.stderr[-2000:])
    refusals = [line for line in done.stderr.splitlines() if line.startswith("udrl.py: error:")]
    needs = "the nn learner needs PyTorch, which is not installed: pip install torch"
    assert refusals == [
        f"udrl.py: error: {needs}",
        f"udrl.py: error: --load: {tmp_path / 'nn.zip'}: {needs}; nothing in it was run",
    ]
    assert "Traceback" not in done.stderr


def test_import_udrl_and_help_import_no_pytorch():
    code = "import sys, udrl; udrl.build_parser().format_help(); print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, encoding="utf-8", cwd=HERE, timeout=60)
    assert done.stdout.strip() == "False", done.stderr


def test_a_learner_registered_as_a_tuple_is_a_learner_wherever_it_is_read(monkeypatch):
    monkeypatch.setitem(udrl.LEARNERS, "tree", (DecisionTreeClassifier, "a single decision tree"))  # as the README
    assert udrl.LEARNERS["tree"] == udrl.Learner(DecisionTreeClassifier, "a single decision tree")
    assert udrl.LEARNERS["tree"].incremental is False and udrl.LEARNERS["tree"].defaults is None


def test_collect_episodes_with_a_policy_needs_its_commands_and_the_scales_by_name():
    rng = np.random.default_rng(0)
    forest = RandomForestClassifier(n_estimators=3, random_state=0).fit(np.zeros((4, 6)), [0, 1, 0, 1])
    envs, scales = udrl.make_envs("CartPole-v0", 3, rng), (0.02, 0.02)
    with pytest.raises(TypeError, match=r"f acts on commands, with scales=\(return_scale, horizon_scale\): give both"):
        udrl.collect_episodes(envs, forest, udrl.one_command((1.0, 1.0), 3), 0.0, rng)
    with pytest.raises(TypeError, match="give both"):  # f acts on no command of its own (it used to get 0 and 1)
        udrl.collect_episodes(envs, forest, None, 0.0, rng, scales=scales)
    with pytest.raises(TypeError):  # not by position
        udrl.collect_episodes([], forest, None, 0.0, rng, scales)
    with pytest.raises(ValueError, match=r"commands must be \(d_r, d_h\), two arrays of 3 values .+, got \(3, 2\)"):
        udrl.collect_episodes(envs, forest, [(500.0, 500.0)] * 3, 0.0, rng, scales=scales)  # a pair per episode


def test_train_runs_with_one_thread_and_leaves_the_threads_as_they_were():
    from threadpoolctl import threadpool_info, threadpool_limits

    seen = []
    with threadpool_limits(2):  # a test process has one (one_thread_per_process): two, to see them put back
        before = {i["filepath"]: i["num_threads"] for i in threadpool_info()}
        udrl.train(udrl.Agent(tiny(learner="nn")), progress=lambda agent: seen.append(threadpool_info()))
        assert seen and all(i["num_threads"] == 1 for found in seen for i in found)  # BLAS and OpenMP, torch's too
        assert {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["filepath"] in before} == before


def test_rf_learns_cartpole_well_above_random_play(trained_cartpole):
    """Random play scores about 22 on CartPole-v0; 30 iterations of the protocol pass 100.
    (Measured: seed 3 scores 138.9; at this budget other seeds range from 29 to 139.)"""
    _, returns = trained_cartpole
    assert returns.mean() >= 100


def test_progress_line_shows_iteration_return_command_rate_and_eta():
    import io

    agent = udrl.Agent(udrl.Settings(iterations=20))  # off a terminal: a line every 2 iterations
    agent.history = [dict(iteration=10, return_mean=54.25, desired_return=60.0, desired_horizon=55.5, seconds=5.0)]
    out = io.StringIO()
    udrl.ProgressLine(out)(agent)
    assert out.getvalue() == "iteration 10/20 | return 54.2 | command (60.0, 55.5) | 2.00 it/s | ETA 5s\n"


def test_progress_line_rate_and_eta_follow_the_recent_pace():
    import io

    agent = udrl.Agent(udrl.Settings(iterations=40))
    seconds = [1.0] * 10 + [3.0] * 10  # iterations 11-20 take three times as long as 1-10
    agent.history = [
        dict(iteration=i, return_mean=1.0, desired_return=1.0, desired_horizon=1.0, seconds=float(sum(seconds[:i])))
        | dict(env_steps=100 * i)  # as many steps every iteration: the pace is all there is to go by
        for i in range(1, 21)
    ]
    out = io.StringIO()
    udrl.ProgressLine(out)(agent)
    assert out.getvalue().endswith("| 0.33 it/s | ETA 1m00s\n")  # 20 more at the last 5's pace, 3 s each


def committed_curve(path: str) -> list[dict]:
    with open(HERE / path, newline="", encoding="utf-8") as f:
        return [
            {k: int(v) if k in ("iteration", "env_steps") else float(v) for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


def eta_seconds(line: str) -> int:
    minutes, seconds = re.search(r"ETA (?:(\d+)m)?(\d+)s", line).groups()
    return 60 * int(minutes or 0) + int(seconds)


def test_the_eta_at_a_fifth_of_the_quick_start_says_it_is_a_lower_bound_and_the_rest_took_longer():
    rows = committed_curve("results/CartPole-v1/rf/seed42/curve.csv")  # the quick start's run, as committed
    line = udrl.ProgressLine(io.StringIO()).line(rows[:100], len(rows))  # 20% done
    remained = rows[-1]["seconds"] - rows[99]["seconds"]  # 341 s: its episodes grew from 112 to 500 steps
    assert line.endswith("or more (episodes are lengthening)")  # no past pace tells it: the line says so
    assert eta_seconds(line) < remained


@pytest.mark.parametrize("done", [250, 400])
def test_once_episodes_stop_lengthening_the_eta_is_within_30_percent_of_what_remained(done):
    rows = committed_curve("results/CartPole-v0/rf/seed42/curve.csv")  # the paper's CartPole agent
    line = udrl.ProgressLine(io.StringIO()).line(rows[:done], len(rows))
    remained = rows[-1]["seconds"] - rows[done - 1]["seconds"]
    assert "or more" not in line and "or less" not in line
    assert abs(eta_seconds(line) - remained) <= 0.3 * remained


def test_the_progress_line_goes_to_stderr_as_it_is_when_the_line_is_printed():
    agent = udrl.Agent(udrl.Settings(iterations=1))
    agent.history = [dict(iteration=1, return_mean=1.0, desired_return=1.0, desired_horizon=1.0, seconds=1.0)]
    progress, err = udrl.ProgressLine(), io.StringIO()
    with contextlib.redirect_stderr(err):
        progress(agent)
    assert err.getvalue().startswith("iteration 1/1 | return 1.0")


def test_the_curves_moving_average_is_defined_from_the_first_iteration():
    assert udrl.moving_average(np.array([1.0, 2.0, 3.0]), 10).tolist() == [1.0, 1.5, 2.0]
    assert udrl.moving_average(np.array([1.0, 2.0, 3.0, 4.0]), 2).tolist() == [1.0, 1.5, 2.5, 3.5]


# --- 9. Why did it act, and does it obey? ------------------------------------------------


@pytest.mark.parametrize("ensemble", [RandomForestClassifier, ExtraTreesClassifier, GradientBoostingClassifier])
def test_path_importance_averaged_over_a_trees_training_samples_is_its_unnormalised_mdi(ensemble):
    buffer = random_buffer("Acrobot-v1", n=40)
    X, y = udrl.training_table(buffer.episodes, (0.02, 0.02), np.random.default_rng(0))
    model = ensemble(n_estimators=20, random_state=0).fit(X, y)
    for k, tree in enumerate(udrl.ensemble_trees(model)):
        # a forest's tree saw a bootstrap sample: each row weighted by how often it was drawn
        weight = (
            np.bincount(model.estimators_samples_[k], minlength=len(X)) if ensemble is RandomForestClassifier else None
        )
        weight = np.ones(len(X)) if weight is None else weight
        drops = udrl.path_drops(tree, X)
        mdi = tree.tree_.compute_feature_importances(normalize=False)
        np.testing.assert_allclose(weight @ drops / weight.sum(), mdi, atol=1e-12)
        assert mdi.sum() > 0


def test_path_importance_is_the_mean_and_std_over_trees_of_each_rows_path_drops():
    X = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
    y = np.array([0, 0, 1, 1])  # feature 0 decides
    model = RandomForestClassifier(n_estimators=4, bootstrap=False, random_state=0).fit(X, y)
    mean, std = udrl.path_importance(model, X)
    # every tree splits once, on feature 0, from Gini 0.5 to two pure children: a drop of 0.5
    np.testing.assert_allclose(mean, [[0.5, 0.0]] * 4)
    np.testing.assert_allclose(std, np.zeros((4, 2)))


@pytest.mark.parametrize("name", ["nn", "knn"])
def test_path_importance_refuses_learners_without_trees_and_points_to_permutation_importance(name):
    model = udrl.new_learner(name, 2, 0)
    with pytest.raises(udrl.UdrlError, match=r"needs trees .* permutation importance works"):
        udrl.path_importance(model, np.zeros((1, 6)))


def test_feature_names_are_the_papers_for_its_environments_and_generic_otherwise():
    assert udrl.feature_names("CartPole-v0", 4) == ["x", "x_dot", "theta", "theta_dot", "d_r", "d_h"]
    assert udrl.feature_names("LunarLander-v3", 8)[:2] == ["x", "y"]
    assert len(udrl.feature_names("Acrobot-v1", 6)) == 8
    assert udrl.feature_names("FrozenLake-v1", 3) == ["s0", "s1", "s2", "d_r", "d_h"]


def test_episode_inputs_rebuild_the_commands_that_f_was_given_while_acting():
    recorder = CommandRecorder()
    rng = np.random.default_rng(0)
    envs = udrl.make_envs("CartPole-v0", 1, rng)
    (e,), _ = udrl.collect_episodes(envs, recorder, udrl.one_command((12.0, 4.0), 1), 0.0, rng, scales=(0.02, 0.02))
    X = udrl.episode_inputs(e, (12.0, 4.0), (0.02, 0.02))
    np.testing.assert_allclose(X[:, -2:] / 0.02, np.vstack(recorder.commands))
    np.testing.assert_array_equal(X[:, :4], e.states)


def test_permutation_importance_credits_only_the_input_that_decides_the_action():
    agent = udrl.Agent(udrl.Settings(env="CartPole-v0"))
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, 6))
    agent.model = agent.policy = DecisionTreeClassifier(random_state=0).fit(X, (X[:, 2] > 0).astype(int))  # theta
    mean, std = udrl.permutation_importances(agent, episodes=5, repeats=3)
    assert mean[2] > 0.2
    assert np.all(mean[[0, 1, 3, 4, 5]] == 0) and np.all(std[[0, 1, 3, 4, 5]] == 0)


@pytest.mark.parametrize("name", list(udrl.LEARNERS))
def test_permutation_importance_gives_one_value_per_input_for_every_learner(name, trained):
    agent = trained(learner=name, iterations=2)
    mean, std = udrl.permutation_importances(agent, episodes=3, repeats=2)
    assert mean.shape == std.shape == (6,)
    assert np.all(np.isfinite(mean)) and np.all(std >= 0)


def test_a_trained_agent_obeys_its_command_asking_for_less_gets_less(trained_cartpole):
    agent, _ = trained_cartpole
    low, high = udrl.command_sweep(agent, [50, 200], [50, 200], episodes=20)
    # measured: 44.1 +- 7.1 for (50, 50) and 163.5 +- 55.2 for (200, 200)
    assert low["desired_return"] == 50 and high["desired_return"] == 200
    assert low["achieved_mean"] < 60 and high["achieved_mean"] > 2 * low["achieved_mean"]


# --- 10. The policy in a few rules -------------------------------------------------------


class HandWritten:
    """A policy written by hand, with the behaviour function's API (classes_, predict_proba) on
    f's scaled inputs [x, x_dot, theta, theta_dot, d_r * 0.02, d_h * 0.02]."""

    classes_ = np.array([0, 1])

    def __init__(self, push_right):
        self.push_right = push_right

    def predict_proba(self, X):
        right = self.push_right(np.asarray(X))
        return np.column_stack([~right, right]).astype(float)


def hand_written_agent(push_right, buffer=None):
    policy = HandWritten(push_right)
    return udrl.Agent(udrl.Settings(env="CartPole-v0"), model=policy, policy=policy, buffer=buffer)


def balance(X):
    """Push right if the pole leans right, or if it is near upright and falling right: a depth-2 tree."""
    return (X[:, 2] > 0.05) | ((X[:, 3] > 0) & (X[:, 2] > -0.05))


def test_a_hand_written_controller_distilled_at_depth_2_takes_its_actions_and_matches_its_return():
    agent = hand_written_agent(balance)
    (row,), (tree,) = udrl.rules_table(agent, [2], episodes=10, rounds=2, episodes_per_round=5)
    assert isinstance(tree, DecisionTreeClassifier) and tree.max_depth == 2 and tree.get_depth() <= 2
    # measured: agreement 0.998 and 0.9975, 199.4 for the controller and 199.2 for its tree
    assert row["agreement_on_rules_states"] >= 0.99 and row["agreement_on_agent_states"] >= 0.99
    assert abs(row["return_mean"] - row["agent_return_mean"]) <= 0.02 * row["agent_return_mean"]
    assert row["agent_return_mean"] > 150


def test_merged_rules_decide_as_the_tree_on_10000_random_inputs_and_print_fewer_lines_than_export_text():
    from sklearn.tree import export_text

    rng = np.random.default_rng(0)
    X = rng.normal(size=(2000, 4))
    y = (X[:, 0] > 0).astype(int) + ((X[:, 1] > 1) & (X[:, 0] > 0))  # three actions
    y = np.where(rng.random(len(y)) < 0.2, rng.integers(3, size=len(y)), y)  # noise: same-action siblings
    tree = DecisionTreeClassifier(max_depth=4, random_state=0).fit(X, y)
    rules = udrl.merged_rules(tree)
    assert len(udrl.rule_paths(rules)) < tree.get_n_leaves()
    inputs = rng.normal(scale=2.0, size=(10_000, 4))
    assert [udrl.rule_in_force(rules, x)[1] for x in inputs] == tree.predict(inputs).tolist()
    text = udrl.rules_text(rules, ["a", "b", "c", "d"], ["left", "stay", "right"])
    assert len(text.splitlines()) < len(export_text(tree).splitlines())
    assert text.splitlines()[0].startswith("a <= ")


def test_watch_it_decide_writes_an_animated_gif_whose_captions_give_the_command_and_the_rule_that_acts(tmp_path):
    from PIL import Image

    agent = hand_written_agent(balance, buffer=random_buffer())
    agent.settings.max_steps = 12  # a short episode
    tree = udrl.distill(agent, depth=2, rounds=2, episodes_per_round=4)
    captions = udrl.watch_it_decide(agent, tree, tmp_path / "watch.gif", every=3)
    (episode,) = udrl.greedy_episodes(agent, (12.0, 12.0), 1, seed=0)  # the same episode
    X = udrl.episode_inputs(episode, (12.0, 12.0), udrl.UNSCALED)
    names, actions = udrl.feature_names("CartPole-v0", 4), ["push left", "push right"]
    assert len(captions) == len(range(0, len(episode), 3)) == Image.open(tmp_path / "watch.gif").n_frames > 1
    for k, caption in enumerate(captions):
        t = 3 * k
        conditions, action = udrl.rule_in_force(udrl.merged_rules(tree), X[t])
        assert caption.startswith(f"step {t + 1} of {len(episode)}: d_r = {12 - t}, d_h = {12 - t}\n")
        assert f"{udrl.condition(names, *conditions[-1])}: {actions[action]}" in caption.replace("\n", " ")


def test_a_split_on_the_desired_return_prints_in_reward_units():
    # asks for more than 20.5 still to collect: push right; the agent sees d_r * 0.02
    agent = hand_written_agent(lambda X: X[:, 4] > 20.5 * 0.02, buffer=random_buffer())
    tree = udrl.distill(agent, depth=1, rounds=2, episodes_per_round=20)
    text = udrl.rules_text(udrl.merged_rules(tree), udrl.feature_names("CartPole-v0", 4), ["left", "right"])
    assert text.splitlines() == ["d_r <= 20.5: left", "d_r > 20.5: right"]
    assert udrl.command_entries(udrl.merged_rules(tree), udrl.feature_names("CartPole-v0", 4)) == ["d_r <= 20.5"]


def test_the_command_enters_the_rules_where_they_split_on_d_r_or_d_h_named_with_the_conditions_above():
    names = ["x", "y", "d_r", "d_h"]
    rules = ("split", 0, 0.5, ("leaf", 0), ("split", 3, 10.0, ("leaf", 1), ("split", 1, 2.0, ("leaf", 0), ("leaf", 1))))
    assert udrl.command_entries(rules, names) == ["d_h <= 10 (where x > 0.5)"]
    assert udrl.command_entries(("split", 1, 2.0, ("leaf", 0), ("leaf", 1)), names) == []


@pytest.mark.parametrize("env_id", ["CartPole-v0", "Acrobot-v1"])
def test_obedience_is_measured_over_the_buffers_returns_to_go_each_with_the_steps_they_took(env_id):
    agent = udrl.Agent(udrl.Settings(env=env_id), buffer=random_buffer(env_id, n=40))
    returns, horizons = udrl.obedience_commands(agent)
    to_go = np.concatenate([np.cumsum(e.rewards[::-1])[::-1] for e in agent.buffer.episodes])
    assert len(returns) == 7 and (np.diff(returns) > 0).all()
    np.testing.assert_allclose(returns[[0, -1]], np.percentile(to_go, [5, 95]))
    per_step = 1 if env_id == "CartPole-v0" else -1  # CartPole pays 1 a step, Acrobot costs 1
    assert np.abs(horizons - per_step * returns).max() <= 1.0


def test_the_rules_return_is_evaluate_of_the_tree_with_the_agents_command_and_command_sweep_runs_on_them(
    trained_cartpole,
):
    agent, _ = trained_cartpole
    (row,), (tree,) = udrl.rules_table(agent, [3], episodes=10, rounds=2, episodes_per_round=5)  # any tree will do
    rules = udrl.rules_agent(tree, agent)
    command = udrl.evaluation_command(agent)
    assert row["return_mean"] == round(float(udrl.evaluate(rules, command, 10, agent.settings.seed + 1).mean()), 2)
    assert row["agent_return_mean"] == round(
        float(udrl.evaluate(agent, command, 10, agent.settings.seed + 1).mean()), 2
    )
    assert rules.settings.return_scale == rules.settings.horizon_scale == 1.0  # the tree reads reward and steps
    assert agent.settings.return_scale == 0.02  # the agent is left as it was
    swept = udrl.command_sweep(rules, [50, 200], [50, 200], episodes=5)
    assert swept[1]["achieved_mean"] == float(udrl.evaluate(rules, (200.0, 200.0), 5, 0).mean())


@pytest.mark.parametrize("name", ["nn", "knn", "gb"])
def test_every_learner_can_be_distilled_it_needs_only_the_agents_actions(name, trained):
    agent = trained(learner=name)
    tree = udrl.distill(agent, depth=2, rounds=2, episodes_per_round=6)
    assert tree.get_depth() <= 2 and set(tree.classes_) <= {0, 1}


def test_rules_name_the_environments_inputs_and_actions_as_gymnasium_documents_them():
    agent = hand_written_agent(balance)
    (row,), (tree,) = udrl.rules_table(agent, [2], episodes=5, rounds=2, episodes_per_round=5)
    text = udrl.rules_summary(agent, tree, row)
    assert "theta" in text and "push left" in text and "push right" in text
    assert text.splitlines()[-1] == "the command enters through: nowhere (these rules do not read d_r or d_h)"
    assert "no depth keeps both" not in text and math.isnan(row["obedience_error"])  # no buffer: no measure
    assert udrl.action_names("Acrobot-v1", 3) == ["torque -1", "torque 0", "torque +1"]
    assert udrl.action_names("LunarLander-v3", 4)[2] == "fire main engine"
    assert udrl.action_names("FrozenLake-v1", 4) == ["action 0", "action 1", "action 2", "action 3"]


def test_rules_that_return_more_than_their_agent_say_why_in_one_line_and_others_do_not():
    agent = hand_written_agent(balance)
    (row,), (tree,) = udrl.rules_table(agent, [2], episodes=5, rounds=2, episodes_per_round=5)
    why = "the rules return more than their agent"
    more = dict(row, return_mean=row["agent_return_mean"] + 1.0, agreement_on_agent_states=0.9)
    lines = udrl.rules_summary(agent, tree, more).splitlines()
    assert lines[1].startswith(why) and lines[1].endswith("(10.0% of its states)")
    assert why not in udrl.rules_summary(agent, tree, dict(row, return_mean=row["agent_return_mean"]))


def rules_row(depth, return_mean, agent_return_mean, obedience_error=0.0, agent_obedience_error=0.0):
    return dict(locals())


def test_the_smallest_depth_within_5_percent_of_the_agent_is_chosen_else_the_largest():
    rows = [rules_row(d, m, -100.0) for d, m in ((1, -130.0), (2, -104.0), (3, -90.0))]
    assert udrl.chosen_index(rows) == 1  # depth 2: -104 is within 5% of -100
    assert udrl.chosen_index(rows[:1]) == 0
    rows = [rules_row(d, m, 200.0) for d, m in ((3, 150.0), (1, 20.0))]
    assert udrl.chosen_index(rows) == 0  # none within 5%: the largest depth


def test_the_chosen_depth_also_obeys_within_5_percent_of_the_agents_return_else_the_best_obeying():
    agent = dict(agent_return_mean=200.0, agent_obedience_error=11.0)  # 5% of 200: an error up to 21 keeps it
    rows = [rules_row(d, 199.0, obedience_error=e, **agent) for d, e in ((2, 62.6), (3, 89.5), (4, 9.5), (6, 20.0))]
    assert udrl.chosen_index(rows) == 2  # depth 3 balances the pole as well, but whatever it is asked
    rows = [rules_row(d, 199.0, obedience_error=e, **agent) for d, e in ((2, 62.6), (3, 40.0))]
    assert udrl.chosen_index(rows) == 1  # none obeys: of those that keep the return, the one nearest


def test_load_with_rules_and_out_writes_the_rules_and_their_table(tmp_path, trained):
    udrl.save_agent(trained(), tmp_path / "agent.zip")
    done = run_main("--load", str(tmp_path / "agent.zip"), "--rules", "2,1", "--out", str(tmp_path / "rules"))
    assert done.returncode == 0, done.stderr
    with open(tmp_path / "rules" / "rules.csv", newline="", encoding="utf-8") as f:
        table = list(csv.reader(f))
    header = "depth,leaves,return_mean,return_std,agent_return_mean,agreement_on_rules_states,agreement_on_agent_states"
    header += ",obedience_error,agent_obedience_error"
    assert table[0] == udrl.RULES_COLUMNS == header.split(",")
    assert [row[0] for row in table[1:]] == ["2", "1"]
    for row in table[1:]:
        assert 0 <= float(row[5]) <= 1 and 0 <= float(row[6]) <= 1 and int(row[1]) <= 2 ** int(row[0])
    text = (tmp_path / "rules" / "rules.txt").read_text(encoding="utf-8")
    assert text.startswith("CartPole-v0 / rf / seed 42 as a tree of depth") and "push" in text
    assert text.splitlines()[0] in done.stdout and "depth 1:" in done.stdout and "depth 2:" in done.stdout


# --- 14. The command line ----------------------------------------------------------------


@pytest.mark.parametrize("name", list(udrl.LEARNERS))
def test_the_command_line_trains_writes_its_files_and_loads_them_for_each_learner(name, tmp_path):
    done = run_main("--env", "CartPole-v0", "--learner", name, *TINY_FLAGS, "--out", str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert "evaluation" in done.stdout and "fitting" in done.stdout
    result = json.loads((tmp_path / "result.json").read_text(encoding="utf-8"))
    assert result["learner"] == name and result["env"] == "CartPole-v0" and len(result["eval_returns"]) == 3
    assert result["settings"]["iterations"] == 2
    for key in ("fit_seconds", "act_seconds", "env_seconds", "eval_seconds", "total_seconds", "env_steps"):
        assert result[key] > 0
    assert result["machine"] == udrl.machine(network=name == "nn")  # what decides the vector kernels (torch: nn's)
    lines = (tmp_path / "curve.csv").read_text(encoding="utf-8").splitlines()
    assert lines[0] == ",".join(udrl.CURVE_COLUMNS) and len(lines) == 3
    loaded = run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "2", "--eval-command", "-50", "60")
    assert loaded.returncode == 0, loaded.stderr
    assert "d_r=-50, d_h=60" in loaded.stdout


BAD_INPUTS = {
    "unknown env": (["--env", "NoSuchEnv-v0"], "unknown environment 'NoSuchEnv-v0'"),
    "continuous actions": (["--env", "Pendulum-v1"], "Pendulum-v1 has Box actions"),
    "unknown learner": (["--learner", "svm"], "unknown learner 'svm'; accepted: nn, rf"),
    "zero iterations": (["--iterations", "0"], "--iterations must be a positive whole number, got 0"),
    "negative buffer": (["--buffer-size", "-5"], "--buffer-size must be a positive whole number, got -5"),
    "epsilon too big": (["--epsilon", "1.5"], "--epsilon must be a probability between 0 and 1, got 1.5"),
    "unknown exploration": (["--exploration", "greedy"], "invalid choice: 'greedy' (choose from 'epsilon', 'sample')"),
    "unknown commands": (["--commands", "step"], "invalid choice: 'step' (choose from 'episode', 'iteration')"),
    "missing agent file": (["--load", "no/such/agent.zip"], f"{Path('no/such/agent.zip')}: no such file"),
    "not an agent": (["--load", "requirements.txt"], "requirements.txt: it is not a saved udrl agent"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_gives_one_line_naming_the_problem_and_exit_status_2(case):
    flags, message = BAD_INPUTS[case]
    done = run_main(*flags)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert message in done.stderr


def test_the_program_itself_refuses_in_one_line_with_exit_status_2(monkeypatch, capsys):
    flags, message = BAD_INPUTS["unknown env"]  # the others call main() (run_main); this one runs the file
    monkeypatch.setattr(sys, "argv", [str(UDRL_PY), *flags])
    monkeypatch.chdir(HERE)
    with pytest.raises(SystemExit) as exited:  # as `python udrl.py FLAGS` runs it, in this interpreter
        runpy.run_path(str(UDRL_PY), run_name="__main__")
    out, err = capsys.readouterr()
    assert exited.value.code == 2 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err and message in err


SETTINGS_MISTAKES = {
    "learner": (dict(learner="svm"), "unknown learner 'svm'; accepted: nn, rf"),
    "buffer_size": (dict(buffer_size=0), "--buffer-size must be a positive whole number, got 0"),
    "iterations": (dict(iterations=2.5), "--iterations must be a positive whole number, got 2.5"),
    "seed": (dict(seed=-1), "--seed must be a whole number, 0 or more, got -1"),
    "last_few": (dict(last_few=800), "--last-few must be at most --buffer-size (700): set the two together, got 800"),
    "a small buffer": (
        dict(buffer_size=5),
        "--last-few must be at most --buffer-size (5): set the two together, got 75",
    ),
    "epsilon": (dict(epsilon=-0.1), "--epsilon must be a probability between 0 and 1, got -0.1"),
    "commands": (dict(commands="step"), "--commands must be 'episode' or 'iteration', got 'step'"),
    "exploration": (dict(exploration="greedy"), "--exploration must be 'epsilon' or 'sample', got 'greedy'"),
    "eval_command": (dict(eval_command=(float("nan"), float("inf"))), "--eval-command must be two finite numbers"),
    "eval_horizon": (dict(eval_command=(100.0, 0.5)), "with the horizon H at least 1, got (100.0, 0.5)"),
    "max_steps": (dict(max_steps=0), "--max-steps must be a positive whole number, got 0"),
}


@pytest.mark.parametrize("case", list(SETTINGS_MISTAKES))
def test_the_python_api_refuses_the_settings_the_command_line_refuses(case):
    changes, message = SETTINGS_MISTAKES[case]
    with pytest.raises(udrl.UdrlError, match=re.escape(message)):
        udrl.train(udrl.Agent(tiny(**changes)))


def test_settings_resolve_learner_aliases_and_case():
    assert udrl.resolved(udrl.Settings(learner="XGBoost")).learner == "gb"
    assert udrl.resolved(udrl.Settings(learner="RF")).learner == "rf"


AGENT = HERE / "results" / "agents" / "CartPole-v0-rf-seed42" / "agent.zip"  # a committed agent
CLI_MISTAKES = {
    "negative seed": (["--seed", "-3"], "--seed must be a whole number, 0 or more, got -3"),
    "non-finite command": (["--eval-command", "nan", "inf"], "--eval-command must be two finite numbers"),
    "out is a file": (["--out", "requirements.txt"], "--out requirements.txt is a file; give a folder"),
    "out under a file": (["--out", "requirements.txt/run"], "--out requirements.txt/run: cannot write there"),
    "ALE without its package": (["--env", "ALE/Pong-v5"], "ALE/Pong-v5: no environments are registered under"),
    "all in any case": (["--learner", "ALL", "--env", "NoSuchEnv-v0"], "unknown environment 'NoSuchEnv-v0'"),
    "scheduler for one run": (
        ["--scheduler", "tcp://127.0.0.1:9"],
        "--scheduler sends a grid's runs side by side: give --seeds N",
    ),
    "rules depth 0": (["--rules", "0"], "--rules: expected depths of 1 or more, separated by commas"),
    "rules not a number": (["--rules", "x"], "--rules: expected depths of 1 or more, separated by commas"),
    "rules half a depth": (["--rules", "1,2.5"], "got '1,2.5'"),
    "jobs for one run": (["--jobs", "2"], "--jobs runs a grid's runs side by side: give --seeds N"),
    "rules, quiet, no out": (["--rules", "2", "--quiet"], "--rules with --quiet prints no rules: give --out DIR"),
    "a flag that does not exist": (["--bogus", "3"], "unrecognized arguments: --bogus 3 (see --help)"),
    "a negative file limit": (["--load", str(AGENT), "--max-agent-mb", "-1"], "--max-agent-mb: expected a positive"),
    "a file limit not a number": (["--load", str(AGENT), "--max-agent-mb", "nan"], "positive number of MB, got nan"),
}


@pytest.mark.parametrize("case", list(CLI_MISTAKES))
def test_every_refusal_of_the_command_line_is_one_line_with_exit_status_2(case):
    flags, message = CLI_MISTAKES[case]
    done = run_main(*flags)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert message in done.stderr and done.stdout == ""


class NoTimeLimit(gym.Env):
    """Never ends by itself: only a step cap stops it."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        return np.zeros(1, dtype=np.float32), 1.0, False, False, {}


gym.register("NoTimeLimit-v0", entry_point=NoTimeLimit)


def test_an_environment_without_a_time_limit_is_capped_at_1000_steps_or_at_max_steps(capsys):
    rng = np.random.default_rng(0)
    (e,), _ = udrl.collect_episodes(udrl.make_envs("NoTimeLimit-v0", 1, rng), None, None, 1.0, rng)
    assert len(e) == udrl.DEFAULT_MAX_STEPS == 1000
    result = udrl.run_one(tiny(env="NoTimeLimit-v0", max_steps=30, iterations=1), None, quiet=False)
    assert result["eval_returns"] == [30.0] * 5
    udrl.run_one(
        tiny(env="NoTimeLimit-v0", iterations=1, eval_episodes=1, warm_up=2, episodes_per_iter=1), None, quiet=False
    )
    assert "note: NoTimeLimit-v0 has no time limit: episodes end at 1000 steps (--max-steps)" in capsys.readouterr().out


def test_tuple_observations_are_flattened_so_blackjack_runs():
    assert udrl.encode_state(gym.make("Blackjack-v1").observation_space, (14, 3, 1)).shape == (32 + 11 + 2,)
    result = udrl.run_one(tiny(env="Blackjack-v1", eval_episodes=20), None, quiet=True)
    assert len(result["eval_returns"]) == 20 and set(result["eval_returns"]) <= {-1.0, 0.0, 1.0}


def test_ctrl_c_during_the_evaluation_still_writes_the_agent_and_the_curve_and_names_them(
    tmp_path, monkeypatch, capsys
):
    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(udrl, "evaluate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        udrl.run_one(tiny(iterations=2), tmp_path, quiet=True)
    assert (
        "interrupted after 2 of 2 iterations; wrote "
        + ", ".join(str(tmp_path / name) for name in ("agent.zip", "curve.csv", "commands.csv"))
        in capsys.readouterr().err
    )
    assert (
        len((tmp_path / "curve.csv").read_text(encoding="utf-8").splitlines()) == 3
        and not (tmp_path / "result.json").exists()
    )
    assert udrl.load_agent(tmp_path / "agent.zip").history[-1]["iteration"] == 2


def test_ctrl_c_while_an_iterations_episodes_run_leaves_commands_and_curve_for_the_same_iterations(
    tmp_path, monkeypatch
):
    calls, collect = [], udrl.collect_episodes

    def interrupted_in_iteration_3(*args, **kwargs):
        calls.append(1)
        if len(calls) == 4:  # the warm-up, iterations 1 and 2, then iteration 3's episodes
            raise KeyboardInterrupt
        return collect(*args, **kwargs)

    monkeypatch.setattr(udrl, "collect_episodes", interrupted_in_iteration_3)
    with pytest.raises(KeyboardInterrupt):
        udrl.run_one(tiny(iterations=5), tmp_path, quiet=True)
    assert len((tmp_path / "curve.csv").read_text(encoding="utf-8").splitlines()) == 1 + 2
    commands = (tmp_path / "commands.csv").read_text(encoding="utf-8").splitlines()
    assert len(commands) == 1 + 4 * 2 and commands[-1].split(",")[:2] == ["7", "2"]


def test_load_with_out_writes_the_new_evaluations_result_and_quiet_prints_nothing(tmp_path):
    udrl.run_one(tiny(), tmp_path / "run", quiet=True)
    done = run_main(
        "--load",
        str(tmp_path / "run/agent.zip"),
        "--eval-command",
        "50",
        "50",
        "--eval-episodes",
        "5",
        "--out",
        str(tmp_path / "again"),
        "--quiet",
    )
    assert done.returncode == 0 and done.stdout == done.stderr == ""
    result = json.loads((tmp_path / "again/result.json").read_text(encoding="utf-8"))
    assert result["eval_command"] == [50.0, 50.0] and len(result["eval_returns"]) == 5
    assert run_main("--summarize", str(tmp_path / "nothing"), "--quiet").returncode == 2


def test_a_resumed_grid_redoes_a_corrupt_run_and_refuses_other_settings(tmp_path, capsys):
    udrl.run_grid(tiny(iterations=2), ["CartPole-v0"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)
    broken = tmp_path / "CartPole-v0/knn/seed2/result.json"
    broken.write_text(broken.read_text(encoding="utf-8")[:40], encoding="utf-8")
    udrl.run_grid(tiny(iterations=2), ["CartPole-v0"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=False)
    assert f"note: {broken} is corrupt (not JSON): taken as missing (a grid runs it again)" in capsys.readouterr().err
    assert json.loads(broken.read_text(encoding="utf-8"))["seed"] == 2
    with pytest.raises(udrl.UdrlError, match="made with --iterations 2, this grid has 3"):
        udrl.run_grid(tiny(iterations=3), ["CartPole-v0"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)


def test_a_grade_is_not_written_over_a_training_run_and_one_found_in_a_grid_is_taken_as_missing(tmp_path):
    udrl.run_grid(tiny(), ["CartPole-v0"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)
    run = tmp_path / "CartPole-v0" / "knn" / "seed2"
    trained = json.loads(read(run / "result.json"))
    done = run_main("--load", str(run / "agent.zip"), "--eval-episodes", "2", "--explain", "--out", str(run))
    said = f"udrl.py: error: --out {run} holds a training run (its result.json): give the grade another folder\n"
    assert done.returncode == 2 and done.stderr == said and read_result(run) == trained
    graded = run_main("--load", str(run / "agent.zip"), "--eval-episodes", "2", "--out", str(tmp_path / "grade"))
    shutil.copy(tmp_path / "grade" / "result.json", run / "result.json")  # a grade there all the same (by hand)
    summarized = run_main("--summarize", str(tmp_path))
    note = f"note: {run / 'result.json'} is not a training run's (it has no settings: a --load's?): taken as missing"
    assert graded.returncode == summarized.returncode == 0 and summarized.stderr.startswith(note)
    with open(tmp_path / "summary.csv", newline="", encoding="utf-8") as f:
        assert [row["seeds"] for row in csv.DictReader(f)] == ["1"]  # the summaries leave it out
    udrl.run_grid(tiny(), ["CartPole-v0"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)  # a resumed grid runs it
    assert read_result(run)["eval_returns"] == trained["eval_returns"] and "settings" in read_result(run)


def test_files_are_written_to_a_temporary_name_then_renamed_and_no_stale_agent_is_left(tmp_path, monkeypatch):
    renamed, real_replace = [], os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: renamed.append((Path(a).name, Path(b).name)) or real_replace(a, b))
    (tmp_path / "agent.zip").write_bytes(b"an older run's agent")
    udrl.run_one(tiny(), tmp_path, quiet=True, save_model=False)
    for name in ("result.json", "curve.csv"):  # a fresh temporary name each: name.<random>.tmp
        assert [b for a, b in renamed if re.fullmatch(rf"{re.escape(name)}\.[0-9a-f]{{12}}\.tmp", a)] == [name]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["commands.csv", "curve.csv", "result.json"]


def test_a_run_locked_by_another_grid_is_left_to_it(tmp_path):
    run = tmp_path / "CartPole-v0/knn/seed2"
    run.mkdir(parents=True)
    with FileLock(run / ".lock"):  # another grid is running seed 2 (the system's lock: a second one fails here too)
        udrl.run_grid(tiny(iterations=2), ["CartPole-v0"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)
    assert (tmp_path / "CartPole-v0/knn/seed1/result.json").exists()
    assert not (run / "result.json").exists()


# What a student's laptop meets: Windows has no fcntl; a Windows or POSIX locale need not be UTF-8.
PORTABLE_GRID = ["--env", "CartPole-v0", "--learner", "knn", "--seeds", "2", *TINY_FLAGS]
ASCII_LOCALE = {"LC_ALL": "C", "PYTHONCOERCECLOCALE": "0", "PYTHONUTF8": "0"}  # text files default to ASCII


def comparable(path: Path):
    """A file's content less what differs from one run to the next (times, pickled bytes, pixels)."""
    if path.suffix in (".zip", ".png"):
        return None
    if path.suffix == ".json":
        return {k: v for k, v in json.loads(path.read_text(encoding="utf-8")).items() if "seconds" not in k}
    if path.suffix == ".csv":
        rows = list(csv.reader(path.read_text(encoding="utf-8").splitlines()))
        keep = [i for i, name in enumerate(rows[0]) if "seconds" not in name]
        return [[row[i] for i in keep] for row in rows]
    return path.read_text(encoding="utf-8")


def test_without_fcntl_and_in_an_ascii_locale_as_on_windows_a_run_a_grid_and_summarize_write_what_they_write_here(
    tmp_path, explained_run
):
    def commands(out):  # a run with everything that writes text, a grid, its summary
        run = [*EXPLAINED_RUN, "--out", str(out / "run")]
        grid = [*PORTABLE_GRID, "--jobs", "1", "--out", str(out / "grid")]  # one process: all of it without fcntl
        return run, grid, ["--summarize", str(out / "grid")]

    # Windows' interpreter, as near as Linux comes: no fcntl, text files ASCII by default, and a
    # text file opened without an encoding an error. All three commands in one interpreter.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONIOENCODING", "LANG", "LC_CTYPE")}
    strict = ["-X", "warn_default_encoding", "-W", "error::EncodingWarning:udrl"]
    code = (
        f"import sys; sys.modules['fcntl'] = None; {IMPORT}; "
        f"sys.exit(max(udrl.main(args) for args in {commands(tmp_path / 'windows')!r}))"
    )
    done = subprocess.run(
        [sys.executable, *strict, "-c", code],
        capture_output=True,
        encoding="utf-8",
        cwd=HERE,
        env={**env, **ASCII_LOCALE},
        timeout=120,
    )
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    shutil.copytree(explained_run, tmp_path / "here" / "run")  # the run, in this interpreter as it is
    assert all(run_main(*args).returncode == 0 for args in commands(tmp_path / "here")[1:])  # the grid, its summary
    written = {}
    for name in ("windows", "here"):
        files = [p for p in sorted((tmp_path / name).rglob("*")) if p.is_file() and p.name != ".lock"]  # holds nothing
        written[name] = {p.relative_to(tmp_path / name): comparable(p) for p in files}
    assert written["windows"] == written["here"]
    assert len(written["windows"]) == 8 + 2 * 4 + 4 and "\u2713" in written["windows"][Path("grid/summary.md")]


HOMEWORK_LEARNERS = {
    "tree": "sklearn.tree:DecisionTreeClassifier",
    "logistic": "sklearn.linear_model:LogisticRegression",
    "bayes": "sklearn.naive_bayes:GaussianNB",  # no random_state: the factory need not take one
    "ridge": "sklearn.linear_model:RidgeClassifier",  # no predict_proba: it acts by predict
    "linear-svm": "sklearn.svm:LinearSVC",
}


@pytest.mark.parametrize("name", list(HOMEWORK_LEARNERS))
def test_a_homework_learner_registered_in_learners_trains_and_is_listed_by_help(name, monkeypatch):
    import importlib

    module, cls = HOMEWORK_LEARNERS[name].split(":")
    monkeypatch.setitem(udrl.LEARNERS, name, (getattr(importlib.import_module(module), cls), "homework"))
    agent = udrl.train(udrl.Agent(tiny(learner=name.upper())))
    assert agent.settings.learner == name and isinstance(agent.model, getattr(importlib.import_module(module), cls))
    s = agent.settings  # the warm-up's episodes, then every iteration's
    assert len(agent.buffer) == s.warm_up + s.iterations * s.episodes_per_iter
    assert agent.buffer.best(1)[0].total_return == max(e.total_return for e in agent.buffer.episodes)
    assert f"  {name:9s} homework" in udrl.build_parser().format_help()


def test_scikit_learns_own_incremental_classifier_registered_as_the_readme_says_trains_on_every_action(monkeypatch):
    from sklearn.linear_model import SGDClassifier

    sgd = functools.partial(SGDClassifier, loss="log_loss")  # its partial_fit needs every class on its first call
    monkeypatch.setitem(udrl.LEARNERS, "sgd", udrl.Learner(sgd, "logistic regression by SGD", incremental=True))
    agent = udrl.train(udrl.Agent(tiny(env="Acrobot-v1", learner="sgd", max_steps=30)))
    assert agent.model.classes_.tolist() == [0, 1, 2] and len(agent.history) == 2


def test_a_classifier_registered_itself_or_a_regressor_is_one_line_and_a_name_in_capitals_is_found(monkeypatch):
    from sklearn.tree import DecisionTreeRegressor

    with pytest.raises(udrl.UdrlError, match=r"give what makes a fresh classifier \(a class, or functools.partial"):
        udrl.LEARNERS["tree"] = (DecisionTreeClassifier(max_depth=4), "a tree, made once: not a maker")
    assert "tree" not in udrl.LEARNERS
    monkeypatch.setitem(udrl.LEARNERS, "MyTree", (functools.partial(DecisionTreeClassifier, max_depth=4), "mine"))
    assert udrl.learner_name("mytree") == udrl.learner_name("MYTREE") == "MyTree"
    agent = udrl.train(udrl.Agent(tiny(learner="MyTree")))
    assert agent.settings.learner == "MyTree" and agent.model.max_depth == 4
    monkeypatch.setitem(udrl.LEARNERS, "regression", (DecisionTreeRegressor, "a regressor, by mistake"))
    done = run_main("--learner", "regression", *TINY_FLAGS)
    said = "udrl.py: error: learner 'regression' is a regressor (DecisionTreeRegressor): f picks actions: a classifier"
    assert done.returncode == 2 and done.stderr == said + "\n"


@pytest.mark.parametrize("name", ["ridge", "linear-svm"])
def test_a_learner_without_probabilities_explains_and_distils_but_cannot_sample_its_actions(
    name, monkeypatch, tmp_path
):
    import importlib

    module, cls = HOMEWORK_LEARNERS[name].split(":")
    monkeypatch.setitem(udrl.LEARNERS, name, (getattr(importlib.import_module(module), cls), "homework"))
    done = run_main("--learner", name, *TINY_FLAGS, "--out", str(tmp_path), "--explain", "--rules", "2")
    assert done.returncode == 0 and (tmp_path / "rules.txt").exists() and (tmp_path / "permutation.csv").exists()
    refused = run_main("--learner", name, *TINY_FLAGS, "--exploration", "sample")
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1
    assert (
        f"--exploration sample draws actions from f's probabilities, and {cls} has no predict_proba" in refused.stderr
    )


@parametrize_with_checks([udrl.TorchBehaviour(max_iter=20), udrl.SAMMERAdaBoost(n_estimators=10)])
def test_udrls_own_classifiers_pass_scikit_learns_estimator_checks(estimator, check):
    # enough for the checks' easy tables, in a few seconds in all: max_iter=20 (at 10 the network is 0.84 accurate on
    # their blobs, just above the 0.83 they ask) and 10 stumps (as accurate there as 50, in a fifth of the time)
    check(estimator)


def test_the_network_learns_its_classes_from_y_unless_told_the_number_of_actions():
    X, rng = np.zeros((6, 5)), np.random.default_rng(0)
    X[:] = rng.normal(size=X.shape)
    assert udrl.TorchBehaviour(max_iter=2).fit(X, ["b", "a", "c"] * 2).classes_.tolist() == ["a", "b", "c"]
    told = udrl.TorchBehaviour(n_actions=4).partial_fit(X, [1] * 6)  # UDRL: every action, seen or not
    assert told.classes_.tolist() == [0, 1, 2, 3] and told.predict_proba(X).shape == (6, 4)
    given = udrl.TorchBehaviour().partial_fit(X, [0] * 6, classes=[0, 1, 2])
    assert given.classes_.tolist() == [0, 1, 2] and given.predict_proba(X).shape == (6, 3)


def test_a_single_decision_tree_gives_per_state_importance(trained):
    agent = trained()
    X, y = udrl.training_table(agent.buffer.episodes, agent.settings.scales, np.random.default_rng(0))
    tree = DecisionTreeClassifier(random_state=0).fit(X, y)
    mean, std = udrl.path_importance(tree, X)
    assert mean.shape == X.shape and np.all(std == 0)  # one tree: nothing to disagree with
    np.testing.assert_allclose(
        mean.mean(axis=0) * len(X), tree.tree_.compute_feature_importances(normalize=False) * len(X), atol=1e-9
    )


def test_pip_install_installs_the_module_and_a_udrl_command_and_nothing_else(tmp_path):
    source = tmp_path / "source"  # a copy: building writes build/ and *.egg-info beside the sources
    shutil.copytree(HERE, source, ignore=shutil.ignore_patterns(".venv*", ".git", "results", "*.ipynb", "__pycache__"))
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            str(source),
        ],
        capture_output=True,
        encoding="utf-8",
        timeout=300,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    import zipfile

    (wheel,) = tmp_path.glob("udrl-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert [n for n in names if not n.startswith("udrl-")] == ["udrl.py"]
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "udrl = udrl:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


def test_lunar_lander_without_box2d_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "Box2D", None)  # import Box2D fails, as where it is not installed
    for name in [m for m in sys.modules if m.startswith("gymnasium.envs.box2d")]:
        monkeypatch.delitem(sys.modules, name)  # imported again (and failing) when LunarLander is made
    done = run_main("--env", "LunarLander-v3")
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "LunarLander-v3 needs Box2D, which is not installed: pip install 'gymnasium[box2d]'" in done.stderr


@pytest.mark.skipif(sys.platform == "win32", reason="Windows sends Ctrl-C to a console, not SIGINT to a process")
def test_ctrl_c_during_training_writes_the_curve_so_far_and_says_so(tmp_path):
    run = ["--env", "CartPole-v0", "--learner", "knn", "--iterations", "100", "--out", str(tmp_path)]  # knn: fits fast
    process = subprocess.Popen(
        [sys.executable, str(UDRL_PY), *run],
        stderr=subprocess.PIPE,
        encoding="utf-8",
        cwd=HERE,
        # a shell's background job starts with SIGINT ignored, and a child would inherit that
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    first = process.stderr.readline()  # the first progress line: training is under way
    assert first.startswith("iteration 10/100")
    time.sleep(0.5)
    process.send_signal(signal.SIGINT)
    rest = process.communicate(timeout=60)[1]
    assert process.returncode == 130
    assert "Traceback" not in rest
    assert f"wrote {tmp_path}/agent.zip, {tmp_path}/curve.csv, {tmp_path}/commands.csv" in rest
    rows = (tmp_path / "curve.csv").read_text(encoding="utf-8").splitlines()
    assert len(rows) >= 11  # header + at least the 10 iterations already reported
    assert len((tmp_path / "commands.csv").read_text(encoding="utf-8").splitlines()) == 1 + 15 * (len(rows) - 1)
    assert (tmp_path / "agent.zip").exists() and not (tmp_path / "result.json").exists()


def test_explain_writes_per_state_and_permutation_importance_and_ranks_the_inputs(tmp_path):
    done = run_main("--env", "CartPole-v0", "--learner", "et", *TINY_FLAGS, "--out", str(tmp_path), "--explain")
    assert done.returncode == 0, done.stderr
    assert "inputs by per-state importance" in done.stdout and "inputs by permutation importance" in done.stdout
    assert " 1. " in done.stdout and "theta_dot" in done.stdout
    rows = (tmp_path / "importance.csv").read_text(encoding="utf-8").splitlines()
    assert rows[0].startswith("step,x,x_dot,theta,theta_dot,d_r,d_h,action,x_mean,x_std,")
    assert rows[1].split(",")[5:7] == ["200.0", "200.0"]  # the evaluation command, unscaled
    assert len(rows) > 8  # one per step of the episode
    assert (tmp_path / "permutation.csv").read_text(encoding="utf-8").splitlines()[
        0
    ] == "input,accuracy_drop_mean,accuracy_drop_std"


def test_explain_without_out_or_with_a_grid_is_refused(tmp_path):
    done = run_main("--explain")
    assert done.returncode == 2 and "--explain needs --out DIR" in done.stderr
    done = run_main("--explain", "--seeds", "2", "--out", str(tmp_path))
    assert done.returncode == 2 and "--explain explains one run" in done.stderr
    assert not list(tmp_path.iterdir())  # refused before anything ran


def test_help_names_every_flag_and_the_learners():
    done = run_main("--help")
    assert done.returncode == 0
    for flag in ("--env", "--learner", "--seed", "--iterations", "--episodes-per-iter", "--warm-up", "--buffer-size"):
        assert flag in done.stdout
    for flag in ("--last-few", "--epsilon", "--eval-episodes", "--eval-command", "--out", "--load", "--quiet"):
        assert flag in done.stdout
    assert "--commands" in done.stdout and "--exploration" in done.stdout
    assert "alias: xgboost" in done.stdout


# --- 13. The comparison grid -------------------------------------------------------------


def test_the_grid_runs_every_combination_and_skips_runs_already_on_disk(worker_grid, tmp_path, monkeypatch):
    results = sorted(worker_grid.glob("*/*/seed*/result.json"))
    assert [p.relative_to(worker_grid).parent.as_posix() for p in results] == [
        "CartPole-v0/homework/seed1",
        "CartPole-v0/homework/seed2",
        "CartPole-v0/knn/seed1",
        "CartPole-v0/knn/seed2",
        "CartPole-v0/rf/seed1",
        "CartPole-v0/rf/seed2",
    ]
    assert all((p.parent / name).exists() for p in results for name in ("agent.zip", "curve.csv", "commands.csv"))
    assert not list(worker_grid.glob("*/*/cross.json"))  # CartPole: one command for every seed
    shutil.copytree(worker_grid, tmp_path, dirs_exist_ok=True)  # a copy to resume: others read the grid too
    kept = {p: p.stat().st_mtime_ns for p in sorted(tmp_path.glob("*/*/seed*/result.json"))}
    (tmp_path / "CartPole-v0/rf/seed2/result.json").unlink()  # as if interrupted during that run
    register_homework_learners(monkeypatch)
    udrl.run_grid(tiny(iterations=2), ["CartPole-v0"], WORKER_GRID, [1, 2], tmp_path, jobs=1, quiet=True)
    again = {p: p.stat().st_mtime_ns for p in sorted(tmp_path.glob("*/*/seed*/result.json"))}
    assert len(kept) == 6
    assert [p for p in again if again[p] != kept.get(p)] == [tmp_path / "CartPole-v0/rf/seed2/result.json"]


def test_a_learner_registered_at_run_time_as_a_tuple_runs_in_the_grids_worker_processes(worker_grid, monkeypatch):
    runs = sorted(worker_grid.glob("CartPole-v0/homework/seed*/result.json"))
    assert [p.parent.name for p in runs] == ["seed1", "seed2"]
    register_homework_learners(monkeypatch)
    for run in runs:  # trained as registered, a HomeworkTree, for its two iterations
        agent = udrl.load_agent(run.parent / "agent.zip")
        assert type(agent.model) is HomeworkTree and len(agent.history) == 2
    with open(worker_grid / "summary.csv", newline="", encoding="utf-8") as f:
        rows = {row["learner"]: row for row in csv.DictReader(f)}
    assert (rows["homework"]["env"], rows["homework"]["seeds"]) == ("CartPole-v0", "1 2")


def test_a_homework_learners_cell_is_cross_evaluated_and_summarized_with_no_flag(tmp_path, monkeypatch):
    monkeypatch.setitem(udrl.LEARNERS, "homework", (HomeworkTree, "homework"))
    base = tiny(env="Acrobot-v1", learner="homework", iterations=2, eval_episodes=2, max_steps=60)
    udrl.run_grid(base, ["Acrobot-v1"], ["homework"], [1, 2], tmp_path, jobs=1, quiet=True)
    assert len(json.loads(read(tmp_path / "Acrobot-v1" / "homework" / "cross.json"))["pairs"]) == 4
    with open(tmp_path / "summary.csv", newline="", encoding="utf-8") as f:
        assert [(row["env"], row["learner"]) for row in csv.DictReader(f)] == [("Acrobot-v1", "homework")]
    monkeypatch.delitem(udrl.LEARNERS, "homework")  # summarize reads runs whatever the registry holds now
    udrl.summarize(tmp_path, quiet=True)
    assert "| homework |" in read(tmp_path / "summary.md")


def test_a_grid_with_rules_distils_each_agent_and_a_resumed_one_distils_the_runs_without_rules(tmp_path, capsys):
    base = tiny(iterations=2)
    udrl.run_grid(base, ["CartPole-v0"], ["rf"], [1, 2], tmp_path, jobs=1, quiet=True)
    assert not list(tmp_path.glob("*/*/seed*/rules.csv"))
    kept = (tmp_path / "CartPole-v0/rf/seed1/result.json").read_text(encoding="utf-8")
    udrl.run_grid(base, ["CartPole-v0"], ["rf"], [1, 2], tmp_path, jobs=1, quiet=False, rules=[1, 2])
    assert "grid: 2 runs, 2 already on disk, 0 to go, 2 to distil, 1 at a time" in capsys.readouterr().err
    for k in (1, 2):
        run = tmp_path / f"CartPole-v0/rf/seed{k}"
        assert (run / "rules.csv").read_text(encoding="utf-8").splitlines()[0] == ",".join(udrl.RULES_COLUMNS)
        assert len((run / "rules.csv").read_text(encoding="utf-8").splitlines()) == 3 and (run / "rules.txt").exists()
    assert (tmp_path / "CartPole-v0/rf/seed1/result.json").read_text(
        encoding="utf-8"
    ) == kept  # distilled, not trained again


def test_the_grid_cross_evaluates_a_cell_and_retrains_a_lost_agent_identically_until_it_has(tmp_path):
    base = tiny(env="Acrobot-v1", iterations=2, eval_episodes=2, max_steps=60)  # short episodes suffice
    udrl.run_grid(base, ["Acrobot-v1"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)
    cell = tmp_path / "Acrobot-v1" / "knn"
    pairs = json.loads((cell / "cross.json").read_text(encoding="utf-8"))["pairs"]
    assert len(pairs) == 4
    own = json.loads((cell / "seed2" / "result.json").read_text(encoding="utf-8"))
    assert next(p for p in pairs if p["agent_seed"] == p["command_seed"] == 2)["returns"] == own["eval_returns"]
    curve = (cell / "seed2" / "curve.csv").read_text(encoding="utf-8")
    (cell / "cross.json").unlink()  # a fresh clone: cross.json not yet made, and no agents
    for agent in cell.glob("seed*/agent.zip"):
        agent.unlink()
    udrl.run_grid(base, ["Acrobot-v1"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)
    assert json.loads((cell / "cross.json").read_text(encoding="utf-8"))["pairs"] == pairs
    strip = [line.rsplit(",", 1)[0] for line in curve.splitlines()]  # all but the seconds column
    assert [
        line.rsplit(",", 1)[0] for line in (cell / "seed2" / "curve.csv").read_text(encoding="utf-8").splitlines()
    ] == strip


def test_summaries_put_the_pooled_evaluation_the_authors_statistic_and_the_papers_value_side_by_side(tmp_path):
    import matplotlib

    backend = matplotlib.get_backend()
    udrl.run_grid(tiny(), ["CartPole-v0"], ["rf"], [1, 2], tmp_path, jobs=1, quiet=True)
    with open(tmp_path / "summary.csv", newline="", encoding="utf-8") as f:
        (row,) = list(csv.DictReader(f))
    results = [
        json.loads((tmp_path / f"CartPole-v0/rf/seed{k}/result.json").read_text(encoding="utf-8")) for k in (1, 2)
    ]
    pooled = np.array(results[0]["eval_returns"] + results[1]["eval_returns"])
    assert (row["env"], row["learner"], row["seeds"]) == ("CartPole-v0", "rf", "1 2")
    assert float(row["eval_mean"]) == pytest.approx(pooled.mean(), abs=0.005)
    assert (row["paper_mean"], row["paper_std"]) == ("188.25", "13.82")
    table = (tmp_path / "summary.md").read_text(encoding="utf-8")
    assert f"| CartPole-v0 | rf | 2 | {pooled.mean():.2f} +- {pooled.std():.2f} | " in table
    assert "\nAt or above the paper: pooled 0 of 1 cells, authors' statistic 0 of 1.\n" in table
    assert f"| rf | {pooled.mean():.2f} / {float(row['authors_value']):.2f} [188.25] |" in table
    curve = (tmp_path / "CartPole-v0.csv").read_text(encoding="utf-8").splitlines()
    assert curve[0] == "iteration,rf_mean,rf_std" and len(curve) == 1 + 2  # the header, then tiny's 2 iterations
    assert (tmp_path / "CartPole-v0.png").read_bytes()[:4] == b"\x89PNG"
    assert matplotlib.get_backend() == backend  # no global state changed behind the caller's back


def fake_run(out, env, learner, seed, returns, command=(200.0, 200.0), machine=None):
    run = out / env / learner / f"seed{seed}"
    run.mkdir(parents=True)
    result = dict(env=env, learner=learner, seed=seed, eval_command=list(command), total_seconds=1.0)
    result.update(eval_returns=returns, eval_mean=float(np.mean(returns)), settings={})  # settings: the defaults
    if machine is not None:
        result["machine"] = machine
    (run / "result.json").write_text(json.dumps(result), encoding="utf-8")
    (run / "curve.csv").write_text("iteration,return_mean\n1,10.0\n2,20.0\n", encoding="utf-8")


def test_summarize_leaves_out_a_run_without_its_curve_or_with_a_corrupt_result_in_one_line_each(tmp_path):
    for seed in (1, 2, 3):
        fake_run(tmp_path, "CartPole-v0", "knn", seed, [10.0 * seed])
    (tmp_path / "CartPole-v0/knn/seed2/curve.csv").unlink()
    corrupt = tmp_path / "CartPole-v0/knn/seed3/result.json"
    corrupt.write_text('{"env": "CartPole-v0", "lea', encoding="utf-8")  # cut short
    done = run_main("--summarize", str(tmp_path))
    assert done.returncode == 0 and done.stderr.count("\n") == 2
    assert f"note: {tmp_path / 'CartPole-v0/knn/seed2'} has no curve.csv: left out of the summaries" in done.stderr
    assert f"note: {corrupt} is corrupt (not JSON): taken as missing" in done.stderr
    with open(tmp_path / "summary.csv", newline="", encoding="utf-8") as f:
        assert [row["seeds"] for row in csv.DictReader(f)] == ["1"]


def test_a_run_records_its_machine_and_summaries_warn_in_one_line_when_machines_dispatch_differently(tmp_path, capsys):
    recorded = udrl.machine()
    assert "X86_V2" in recorded["numpy_simd"] or not recorded["numpy_simd"][0].startswith("X86")
    assert recorded["torch_cpu"] in ("DEFAULT", "AVX2", "AVX512", "ZVECTOR", "VSX", "SVE256")
    assert recorded["blas"] and recorded["blas"][0].startswith("openblas")
    assert udrl.machine(network=False) == recorded | dict(torch_cpu=None)  # a run that never calls torch
    avx2 = dict(numpy_simd=["X86_V2", "X86_V3"], torch_cpu="AVX2", blas=["openblas Haswell"])
    avx512 = dict(numpy_simd=["X86_V2", "X86_V3", "X86_V4"], torch_cpu="AVX512", blas=["openblas SkylakeX"])
    for seed, machine in ((1, avx2), (2, avx2), (3, None)):  # None: a run from before machines were recorded
        fake_run(tmp_path, "CartPole-v0", "nn", seed, [200.0], machine=machine)
    fake_run(tmp_path, "CartPole-v0", "rf", 1, [200.0], machine=avx2 | dict(torch_cpu=None))  # rf: no torch
    udrl.summarize(tmp_path)
    assert capsys.readouterr().err == ""  # one kind of machine
    fake_run(tmp_path, "CartPole-v0", "nn", 4, [200.0], machine=avx512)
    udrl.summarize(tmp_path)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "mixes machines that dispatch differently" in err
    assert "X86_V2 X86_V3 | AVX2 | openblas Haswell: 2 runs" in err and "AVX512 | openblas SkylakeX: 1 run;" in err
    assert "X86_V2 X86_V3 | openblas Haswell: 1 run)" in err  # the rf run, without torch


def test_the_authors_statistic_is_the_median_of_seed_means_without_a_cross_evaluation(tmp_path):
    episodes = {42: [10.0, 20.0, 90.0], 43: [100.0, 100.0, 100.0], 44: [0.0, 30.0, 30.0]}
    for seed, returns in episodes.items():
        fake_run(tmp_path, "CartPole-v0", "knn", seed, returns)
    udrl.summarize(tmp_path)
    with open(tmp_path / "summary.csv", newline="", encoding="utf-8") as f:
        (row,) = list(csv.DictReader(f))
    assert row["seed_means"] == "40.00 100.00 20.00"
    assert float(row["eval_mean"]) == pytest.approx(480 / 9, abs=0.005)  # pooled over all 9 episodes
    assert (row["authors_rule"], float(row["authors_value"])) == ("median of seed means", 40.0)
    table = (tmp_path / "summary.md").read_text(encoding="utf-8")
    assert "| CartPole-v0 | knn | 3 | 53.33 +- 40.55 | 40.00 (median of seed means) | 85.11 +- 50.30 |" in table


def test_the_authors_statistic_is_the_selected_pairs_median_and_std_with_a_cross_evaluation(tmp_path):
    fake_run(tmp_path, "Acrobot-v1", "gb", 1, [-300.0, -500.0], (-90.0, 95.0))
    fake_run(tmp_path, "Acrobot-v1", "gb", 2, [-150.0, -170.0], (-80.0, 85.0))
    pairs = [
        dict(agent_seed=a, command_seed=c, command=command, returns=returns)
        for a, c, command, returns in [
            (1, 1, [-90.0, 95.0], [-300.0, -500.0]),
            (1, 2, [-80.0, 85.0], [-200.0, -240.0]),
            (2, 1, [-90.0, 95.0], [-90.0, -100.0]),  # the best: median -95, std 5
            (2, 2, [-80.0, 85.0], [-150.0, -170.0]),
        ]
    ]
    (tmp_path / "Acrobot-v1" / "gb" / "cross.json").write_text(json.dumps({"pairs": pairs}), encoding="utf-8")
    udrl.summarize(tmp_path)
    with open(tmp_path / "summary.csv", newline="", encoding="utf-8") as f:
        (row,) = list(csv.DictReader(f))
    assert float(row["eval_mean"]) == -280.0  # pooled: each agent with its own command
    assert (float(row["authors_value"]), float(row["authors_std"])) == (-95.0, 5.0)
    assert row["authors_pair"] == "agent 2, command 1 (-90,95)"
    table = (tmp_path / "summary.md").read_text(encoding="utf-8")
    assert "| -95.00 +- 5.00 (best of 4 pairs; agent 2, command 1 (-90,95)) ✓ | -100.00 +- 34.71 |" in table
    assert "pooled 0 of 1 cells, authors' statistic 1 of 1." in table


@contextlib.contextmanager
def lab_cluster(folder: Path, workers: int):
    """A Dask scheduler and `workers` single-threaded workers, each a process of its own, started
    as a lab's operator starts them: in a folder that is not the checkout, without PYTHONPATH, on
    this machine's loopback address. Yields the scheduler's address and the worker processes;
    every process is stopped on the way out, also when the test fails."""
    from distributed import Client

    folder.mkdir()
    dask = str(Path(sys.executable).parent / "dask")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    quiet = dict(cwd=folder, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    file = folder / "scheduler.json"
    flags = ["--host", "127.0.0.1", "--no-dashboard"]
    processes = [subprocess.Popen([dask, "scheduler", *flags, "--port", "0", "--scheduler-file", str(file)], **quiet)]
    try:
        for _ in range(300):
            if file.exists():
                break
            time.sleep(0.2)
        address = json.loads(file.read_text(encoding="utf-8"))["address"]
        worker = [dask, "worker", address, *flags, "--nthreads", "1", "--no-nanny"]
        processes += [subprocess.Popen(worker, **quiet) for _ in range(workers)]
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(workers, timeout=60)
        yield address, processes[1:]
    finally:
        for process in processes:
            process.kill()
            process.wait()


def same_runs(a: Path, b: Path) -> None:
    """Every run of two grid folders has the same curve (less its seconds) and evaluation, and
    every cell the same cross-evaluation."""
    runs = sorted(p.parent.relative_to(a) for p in a.glob("*/*/seed*/result.json"))
    assert runs and runs == sorted(p.parent.relative_to(b) for p in b.glob("*/*/seed*/result.json"))
    for run in runs:
        curves = [
            [row.rsplit(",", 1)[0] for row in (d / run / "curve.csv").read_text(encoding="utf-8").splitlines()]
            for d in (a, b)
        ]
        assert curves[0] == curves[1], run
        evaluations = [
            json.loads((d / run / "result.json").read_text(encoding="utf-8"))["eval_returns"] for d in (a, b)
        ]
        assert evaluations[0] == evaluations[1], run
    cells = sorted(p.relative_to(a) for p in a.glob("*/*/cross.json"))
    assert cells == sorted(p.relative_to(b) for p in b.glob("*/*/cross.json"))
    assert all((a / c).read_text(encoding="utf-8") == (b / c).read_text(encoding="utf-8") for c in cells)
    assert not list(a.glob("**/*.tmp")) and not list(b.glob("**/*.tmp"))


# Acrobot: its seeds have commands of their own, so each cell is cross-evaluated too (episodes
# cut at 60 steps: what is tested is the grid, not Acrobot)
LAB_GRID = ["--env", "Acrobot-v1", "--learner", "rf", "knn", "--seeds", "2", *TINY_FLAGS, "--max-steps", "60"]


def test_the_lab_path_runs_on_processes_started_outside_the_checkout_survives_a_killed_worker_and_resumes(
    tmp_path, request
):
    import threading

    def kill_a_worker_once_a_run_is_in(workers):  # a lab machine goes down mid-grid
        while not list((tmp_path / "cluster").glob("*/*/seed*/result.json")):
            time.sleep(0.05)
        workers[1].kill()  # Dask gives its run to the other worker

    with lab_cluster(tmp_path / "lab", workers=2) as (address, workers):
        threading.Thread(target=kill_a_worker_once_a_run_is_in, args=(workers,), daemon=True).start()
        done = run_main(*LAB_GRID, "--out", str(tmp_path / "cluster"), "--scheduler", address)  # the grid, here
        assert done.returncode == 0, done.stderr
        assert workers[1].poll() is not None and workers[0].poll() is None  # one worker was lost, one finished
        lines = done.stderr.splitlines()
        assert lines[0].startswith(f"grid: 4 runs, 0 already on disk, 4 to go, on the cluster at {address}")
        assert lines[0].endswith("(2 workers)") and lines[1].startswith("runs 1/4 | last: Acrobot-v1 "), lines
        assert "runs 4/4" in done.stderr and "cross-evaluated Acrobot-v1 knn: 2 agents x 2 commands" in done.stderr
        again = run_main(*LAB_GRID, "--out", str(tmp_path / "cluster"), "--scheduler", address)
    assert again.returncode == 0 and "grid: 4 runs, 4 already on disk, 0 to go, on the cluster at" in again.stderr
    assert "| Acrobot-v1 | knn | 2 |" in (tmp_path / "cluster/summary.md").read_text(encoding="utf-8")
    same_runs(tmp_path / "cluster", request.getfixturevalue("lab_grid_reference"))  # cross-evaluations too


def test_a_cluster_that_cannot_run_the_grid_is_one_line_within_a_bounded_time(tmp_path, monkeypatch):
    from distributed import LocalCluster

    monkeypatch.setattr(udrl, "CLUSTER_TIMEOUT", 0.5)
    with LocalCluster(n_workers=0, processes=False, dashboard_address=":0") as cluster:  # no worker at all
        # it returns (measured: after about half a second, CLUSTER_TIMEOUT) where it used to wait forever
        done = run_main(
            "--env", "CartPole-v0", "--seeds", "2", "--out", str(tmp_path), "--scheduler", cluster.scheduler_address
        )
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert f"--scheduler: no worker joined the cluster at {cluster.scheduler_address} within 0.5 s" in done.stderr


def test_a_grid_killed_outright_then_started_again_finishes_as_an_uninterrupted_one(tmp_path, request):
    flags = [*LAB_GRID, "--out", str(tmp_path / "killed")]  # one run at a time: one process to kill
    grid = subprocess.Popen(
        [sys.executable, str(UDRL_PY), *flags],
        stderr=subprocess.PIPE,
        encoding="utf-8",
        cwd=HERE,
    )
    assert grid.stderr.readline().startswith("grid: 4 runs")
    assert grid.stderr.readline().startswith("runs 1/4")  # one run is in, the next under way
    grid.kill()  # a power cut: no clean-up (SIGKILL; on Windows, TerminateProcess)
    grid.wait()
    assert len(list((tmp_path / "killed").glob("*/*/seed*/result.json"))) < 4
    assert run_main(*flags, "--quiet").returncode == 0  # the same command again, here
    same_runs(tmp_path / "killed", request.getfixturevalue("lab_grid_reference"))


def test_a_full_disk_is_one_line_naming_the_file_and_leaves_the_earlier_run_as_it_was(tmp_path, monkeypatch):
    assert run_main("--env", "CartPole-v0", *TINY_FLAGS, "--out", str(tmp_path)).returncode == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    real_open = Path.open

    def disk_fills_at_result(path, mode="r", *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        if path.name.startswith("result.json.") and mode == "xb":
            with f:
                f.write(b'{\n "env": "Cart')  # half of it is on disk, then no space is left
            raise OSError(errno.ENOSPC, "No space left on device")
        return f

    monkeypatch.setattr(Path, "open", disk_fills_at_result)
    done = run_main("--env", "CartPole-v0", *TINY_FLAGS, "--seed", "7", "--out", str(tmp_path))
    after_training = [line for line in done.stderr.splitlines() if not line.startswith("iteration ")]
    assert done.returncode == 2 and len(after_training) == 1  # the progress lines, then one line
    assert f"the disk is full: {tmp_path}/result.json could not be written" in done.stderr
    assert "CartPole-v0 / rf / seed 7: evaluation" in done.stdout  # what the run found, printed before the files
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no new file, no temporary one


def test_a_scheduler_that_does_not_answer_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(udrl, "CLUSTER_TIMEOUT", 0.5)  # it tries for 10 s at the most: for the test, half a second
    done = run_main("--env", "CartPole-v0", "--seeds", "2", "--out", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9")
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "--scheduler: no Dask scheduler answers at 'tcp://127.0.0.1:9'" in done.stderr


def test_a_grid_needs_out_and_summarize_needs_runs(tmp_path):
    done = run_main("--learner", "rf", "knn")
    assert done.returncode == 2 and "needs --out DIR" in done.stderr
    done = run_main("--summarize", str(tmp_path))
    assert done.returncode == 2 and f"no runs under {tmp_path}" in done.stderr


# --- What a homework meets: the tooling's edge cases -------------------------------------


def test_load_with_rules_distils_with_the_evaluations_episodes_not_the_files(tmp_path, trained):
    udrl.save_agent(trained(eval_episodes=5), tmp_path / "agent.zip")
    done = run_main(
        "--load", str(tmp_path / "agent.zip"), "--eval-episodes", "3", "--rules", "1", "--out", str(tmp_path)
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(read(tmp_path / "result.json"))
    with open(tmp_path / "rules.csv", newline="", encoding="utf-8") as f:
        (row,) = list(csv.DictReader(f))
    assert len(result["eval_returns"]) == 3 and float(row["agent_return_mean"]) == round(result["eval_mean"], 2)


def test_the_training_curves_band_is_smoothed_as_its_line_is(tmp_path, monkeypatch):
    from matplotlib.axes import Axes

    drawn = {}
    monkeypatch.setattr(Axes, "fill_between", lambda self, x, low, high, **kw: drawn.update(low=low, high=high))
    curves = {"rf": np.array([[0.0, 10.0, 0.0, 10.0], [2.0, 12.0, 2.0, 12.0]])}  # mean 1, 11, ...; std 1
    udrl.plot_curves("CartPole-v0", curves, tmp_path / "c.png", smooth=2)
    mean = curves["rf"].mean(axis=0)
    assert drawn["low"].tolist() == udrl.moving_average(mean - 1.0, 2).tolist() == [0.0, 5.0, 5.0, 5.0]
    assert drawn["high"].tolist() == udrl.moving_average(mean + 1.0, 2).tolist()


def test_the_network_leaves_torchs_random_numbers_as_they_were_and_takes_random_state_none():
    import torch

    X, y = np.random.default_rng(0).normal(size=(40, 4)), np.arange(40) % 2
    before = torch.random.get_rng_state()
    first = udrl.TorchBehaviour(max_iter=1, random_state=3).fit(X, y)
    assert torch.equal(torch.random.get_rng_state(), before)
    again = udrl.TorchBehaviour(max_iter=1, random_state=3).fit(X, y)  # the same seed: the same network
    assert np.array_equal(first.predict_proba(X), again.predict_proba(X))
    assert udrl.TorchBehaviour(max_iter=1, random_state=None).fit(X, y).predict(X).shape == (40,)


def test_adaboost_on_an_estimator_that_is_not_a_tree_acts_as_scikit_learn_does(monkeypatch):
    from sklearn.ensemble import AdaBoostClassifier
    from sklearn.linear_model import LogisticRegression

    monkeypatch.setitem(udrl.LEARNERS, "boosted", (lambda: AdaBoostClassifier(LogisticRegression()), "boosted"))
    agent = udrl.train(udrl.Agent(tiny(learner="boosted")))
    assert agent.policy is agent.model  # nothing flat to walk: its own predict_proba


def test_a_quiet_grid_cross_evaluates_agents_of_another_scikit_learn_without_a_word(tmp_path, capfd):
    base = tiny(env="Acrobot-v1", iterations=2, eval_episodes=2, max_steps=60)
    udrl.run_grid(base, ["Acrobot-v1"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)
    for path in tmp_path.glob("Acrobot-v1/knn/seed*/agent.zip"):  # as if saved with another scikit-learn
        with zipfile.ZipFile(path) as z:
            members = {name: z.read(name) for name in z.namelist()}
        meta = json.loads(members["agent.json"])
        meta["versions"]["scikit-learn"] = "0.0"
        with zipfile.ZipFile(path, "w") as z:
            for name, data in {**members, "agent.json": json.dumps(meta)}.items():
                z.writestr(name, data)
    (tmp_path / "Acrobot-v1/knn/cross.json").unlink()
    capfd.readouterr()
    udrl.run_grid(base, ["Acrobot-v1"], ["knn"], [1, 2], tmp_path, jobs=1, quiet=True)  # cross-evaluates again
    assert (tmp_path / "Acrobot-v1/knn/cross.json").exists()
    assert capfd.readouterr().err == ""  # the workers' loads are quiet: no version note


def test_run_one_asked_to_explain_without_a_folder_says_so_before_training(monkeypatch):
    monkeypatch.setattr(udrl, "train", lambda *a: pytest.fail("trained"))
    with pytest.raises(udrl.UdrlError, match=r"explaining writes importance\.csv and permutation\.csv"):
        udrl.run_one(tiny(), None, quiet=True, explained=True)


def test_all_beside_other_learners_and_run_flags_beside_load_are_refused_in_one_line(tmp_path, trained):
    done = run_main("--learner", "all", "rf")
    assert done.returncode == 2 and "--learner all means the paper's six: give it alone" in done.stderr
    udrl.save_agent(trained(), tmp_path / "agent.zip")
    done = run_main("--load", str(tmp_path / "agent.zip"), "--acting", "model", "--max-steps", "10")
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "--acting, --max-steps cannot change it" in done.stderr
    assert (
        run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "2", "--eval-command", "9", "9").returncode
        == 0
    )


# --- What the README and the tutorial say, against the code ---------------------------------

NUMBER_WORDS = {3: "three", 6: "six"}


def markdown_of_the_tutorial() -> str:
    cells = json.loads(read(HERE / "tutorial.ipynb"))["cells"]
    return "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")


@TUTORIAL
def test_the_readme_and_the_tutorial_count_the_learners_and_environments_that_the_comparison_runs():
    learners, envs = NUMBER_WORDS[len(udrl.PAPER_LEARNERS)], NUMBER_WORDS[len(udrl.PAPER_TABLE4)]
    assert f"## Results: {learners} learners, {envs} environments" in read(HERE / "README.md")
    assert f"{learners} learners on {envs} environments" in markdown_of_the_tutorial()


def test_the_readmes_everyday_flags_exist_and_every_flag_has_a_help_text():
    table = read(HERE / "README.md").split("## Everyday flags")[1].split("\n\n|")[1].split("\n\n")[0]
    named = set(re.findall(r"`(--[a-z][a-z-]*)", table))
    text = udrl.build_parser().format_help().split("\noptions:\n")[1]
    accepted = set(re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", text))
    rows = [line for line in table.splitlines() if line.startswith("| `--")]
    assert 5 <= len(rows) <= 10 and named <= accepted  # at most ten everyday flags, each one that exists
    # each option's entry: its flags, then its help text beside them (two spaces on) or on the lines below
    entries = re.split(r"\n(?=  -)", text.strip("\n"))
    without = [e for e in entries if not re.search(r"\S {2,}\S", e.split("\n")[0]) and "\n                  " not in e]
    assert len(entries) == len(accepted) and without == []


def test_every_package_udrl_imports_is_declared_and_the_versions_the_readme_names_are_declared_ones():
    import ast
    import importlib.metadata
    import tomllib

    project = tomllib.loads(read(HERE / "pyproject.toml"))["project"]
    declared = [*project["dependencies"], *(r for extra in project["optional-dependencies"].values() for r in extra)]
    lowest = dict(re.match(r"([\w-]+)>=([\w.]+)", requirement).groups() for requirement in declared)
    lock = dict(line.split("==") for line in read(HERE / "requirements.txt").split())
    modules = set()
    for node in ast.walk(ast.parse(read(UDRL_PY))):
        if isinstance(node, ast.Import):
            modules |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            modules.add(node.module.split(".")[0])
    distributions = importlib.metadata.packages_distributions()
    imported = {d.lower() for m in modules - set(sys.stdlib_module_names) - {"udrl"} for d in distributions[m]}
    core = {"numpy", "scipy", "scikit-learn", "torch", "gymnasium", "filelock", "threadpoolctl"}
    assert imported == core | {"distributed", "matplotlib"}  # the cluster, the plots
    assert imported <= set(lowest) and imported <= set(lock)  # declared as a range, and locked
    assert set(lowest) <= set(lock)
    readme = read(HERE / "README.md")
    names = "|".join(map(re.escape, lowest))
    named = re.findall(rf"\b({names})(?:==| )(\d+\.\d+\.\d+)", readme)
    assert len(named) >= 5
    for name, version in named:
        assert version in (lowest[name], lock[name]), (name, version)


@TUTORIAL
def test_the_tutorials_text_gives_only_the_durations_that_its_committed_run_printed():
    notebook = json.loads(read(HERE / "tutorial.ipynb"))
    outputs = [o for c in notebook["cells"] if c["cell_type"] == "code" for o in c["outputs"]]
    printed = "".join("".join(o.get("text", "")) for o in outputs)  # a stream's text is stored as a list of lines
    durations = r"\b(\d+|one|two|three|four|five|six|seven|eight|nine|ten)\s*(seconds?|minutes?|hours?|min)\b|\d+m\d+s"
    estimates = r"an estimate: about \d+ min;"  # each exercise's working time, labelled as an estimate
    assert len(re.findall(estimates, markdown_of_the_tutorial())) == 10
    said = re.sub(rf"(notebook ran|solution ran) in (\d+m\d+s|\d+s)|{estimates}", "", markdown_of_the_tutorial())
    assert re.findall(durations, said, flags=re.IGNORECASE) == []  # none typed but those below
    (total,) = re.findall(r"the notebook ran in (\d+m\d+s)", printed)
    assert f"the notebook ran in {total} on a\n2-core machine" in markdown_of_the_tutorial()
    minutes, seconds = map(int, re.fullmatch(r"(\d+)m(\d+)s", total).groups())
    assert 60 * minutes + seconds <= 5 * 60  # one class period's lesson: 5 minutes at most on 2 cores
    for n, time_taken in re.findall(r"\(exercise (\d+): (\w+)\)", printed):
        assert re.search(
            rf"\n{n}\. \*\*.*?its solution ran in {time_taken}\)", markdown_of_the_tutorial(), flags=re.DOTALL
        )
    assert len(re.findall(r"its solution ran in", markdown_of_the_tutorial())) == 10
    assert f"ran in {total} on 2 cores" in " ".join(read(HERE / "README.md").split())  # the README says the same


# --- The committed agents ----------------------------------------------------------------

COMMITTED_AGENTS = sorted((HERE / "results" / "agents").glob("*/agent.zip"))


@pytest.mark.parametrize("path", COMMITTED_AGENTS, ids=lambda path: path.parent.name)
def test_each_committed_agent_loads_and_evaluates_to_the_returns_recorded_beside_it(path):
    recorded = json.loads(read(path.parent / "result.json"))
    agent = udrl.load_agent(path, quiet=True)
    assert agent.settings.seed == recorded["seed"] and len(agent.history) == recorded["settings"]["iterations"]
    command = udrl.evaluation_command(agent)
    assert list(command) == recorded["eval_command"]
    returns = udrl.evaluate(agent, command, len(recorded["eval_returns"]), seed=agent.settings.seed + 1)
    assert returns.tolist() == recorded["eval_returns"]


def test_the_tutorials_agents_are_committed_within_20_mb_and_the_readmes_gif_is_animated_within_2_mb():
    from PIL import Image

    assert {p.parent.name for p in COMMITTED_AGENTS} == {
        "CartPole-v0-rf-seed42",
        "CartPole-v0-rf-seed42-iteration100",
        "Acrobot-v1-rf-seed44",
        "CartPole-v1-rf-seed44",
    }
    assert sum(f.stat().st_size for f in (HERE / "results" / "agents").rglob("*") if f.is_file()) <= 20e6
    for path in COMMITTED_AGENTS:  # f as data: its table in at most 100 kB; a file within the limit --load reads
        with zipfile.ZipFile(path) as z:
            assert sum(z.getinfo(f"table/{n}.npy").compress_size for n in "Xy") <= 100e3
            assert sum(i.file_size for i in z.infolist()) <= udrl.AGENT_LIMIT_MB * 2**20 / 4
    gif = HERE / "results" / "agents" / "CartPole-v1-rf-seed44" / "watch.gif"
    assert gif.stat().st_size <= 2e6 and Image.open(gif).n_frames > 50
    assert "results/agents/CartPole-v1-rf-seed44/watch.gif" in read(HERE / "README.md")


# --- The tutorial ------------------------------------------------------------------------


def tutorial_function(name: str):
    """A function as the tutorial defines it in one of its cells, run here as the notebook runs it."""
    notebook = json.loads(read(HERE / "tutorial.ipynb"))
    (cell,) = [c for c in notebook["cells"] if "".join(c["source"]).startswith(f"def {name}(")]
    code = "".join(cell["source"]).split("\n\n\n")[0]  # the definition, not the demonstration after it
    namespace = {"np": np, "udrl": udrl}
    exec(compile(code, "tutorial.ipynb", "exec"), namespace)
    return namespace[name], code


ALGORITHM_1_SETTINGS = {  # every setting algorithm_1 can express (all but acting='fast': it acts with f itself)
    "rf": dict(learner="rf"),
    "nn": dict(learner="nn", warm_up=None),
    "one command an iteration": dict(learner="et", commands="iteration"),
    "every segment": dict(learner="knn", segments="all", warm_up=4),
    "rf sampling": dict(learner="rf", exploration="sample"),
    "another return scale": dict(learner="gb", return_scale=0.05, horizon_scale=0.01),
    "max steps": dict(learner="adaboost", max_steps=20),
    "a registered learner": dict(learner="homework"),
}


@TUTORIAL
@pytest.mark.parametrize("name", list(ALGORITHM_1_SETTINGS))
def test_the_tutorials_algorithm_1_by_hand_gives_exactly_the_curve_of_train(name, monkeypatch):
    monkeypatch.setitem(udrl.LEARNERS, "homework", (HomeworkTree, "homework"))
    algorithm_1, code = tutorial_function("algorithm_1")
    assert len(code.splitlines()) <= 40
    settings = tiny(**ALGORITHM_1_SETTINGS[name])
    trained = udrl.train(udrl.Agent(settings))
    assert algorithm_1(settings) == [row["return_mean"] for row in trained.history]


def test_the_algorithms_sections_use_no_name_before_it_is_defined():
    source = read(UDRL_PY)
    tree = ast.parse(source)
    end = source[: source.index("# 9. The network")].count("\n")  # sections 1-8 end on this line
    assert end <= 812
    defined = {}  # each module-level name: the line of its definition
    for node in tree.body:
        for target in node.targets if isinstance(node, ast.Assign) else [node]:
            if isinstance(target, (ast.Name, ast.FunctionDef, ast.ClassDef)):
                defined.setdefault(target.id if isinstance(target, ast.Name) else target.name, node.lineno)
    ahead = sorted(
        (node.id, node.lineno)
        for top in tree.body
        if 80 < top.lineno <= end
        for node in ast.walk(top)
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load) and defined.get(node.id, 0) > top.lineno
    )
    assert ahead == []


# --- What a homework meets ---------------------------------------------------------------


class NoisyForest(RandomForestClassifier):
    """A student's forest that computes its probabilities its own way: the fast path must not stand in for it."""

    def predict_proba(self, X):
        p = super().predict_proba(X)
        return p[:, ::-1]  # every choice the other way round


def test_a_subclass_of_a_forest_acts_by_its_own_predict_proba_not_the_parents_fast_path():
    X, y = np.random.default_rng(0).random((40, 6)), np.arange(40) % 2
    forest, plain = (kind(n_estimators=5, random_state=0).fit(X, y) for kind in (NoisyForest, RandomForestClassifier))
    assert udrl.acting_policy(forest) is forest and isinstance(udrl.acting_policy(plain), udrl.FlatForest)
    assert np.array_equal(udrl.acting_policy(forest).predict_proba(X), plain.predict_proba(X)[:, ::-1])


def test_update_registers_each_learner_as_an_assignment_does(monkeypatch):
    monkeypatch.setattr(udrl, "LEARNERS", udrl.Registry(udrl.LEARNERS))
    udrl.LEARNERS.update(
        {"tree": (DecisionTreeClassifier, "a single decision tree")}, stump=(DecisionTreeClassifier, "s")
    )
    assert udrl.LEARNERS["tree"] == udrl.Learner(DecisionTreeClassifier, "a single decision tree")
    assert isinstance(udrl.LEARNERS["stump"], udrl.Learner)


def test_a_built_in_name_registered_again_is_what_every_grid_worker_trains(worker_grid, monkeypatch):
    register_homework_learners(monkeypatch)  # knn: a 1-NN
    for seed in (1, 2):
        alone = udrl.train(udrl.Agent(tiny(iterations=2, learner="knn", seed=seed)))  # the 1-NN, here
        with open(worker_grid / f"CartPole-v0/knn/seed{seed}/curve.csv", newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        assert [float(r["return_mean"]) for r in rows] == [r["return_mean"] for r in alone.history]


def test_the_suite_runs_against_a_renamed_copy_named_in_one_place_and_skips_the_tutorial_without_it(tmp_path):
    (tmp_path / "udrl_mine.py").write_text(read(UDRL_PY), encoding="utf-8")
    (tmp_path / "test_udrl.py").write_text(read(Path(__file__)), encoding="utf-8")
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"}, "UDRL_MODULE": "udrl_mine"}
    chosen = "saved_agent_loads_and_evaluates_exactly or tutorial_runs_top_to_bottom or (crafted and front)"
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", chosen, "test_udrl.py"],
        capture_output=True,
        encoding="utf-8",
        cwd=tmp_path,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0 and "3 passed, 1 skipped" in done.stdout, done.stdout[-2000:]


def test_a_second_run_into_the_same_out_leaves_none_of_the_first_runs_rules_or_importances(tmp_path, explained_run):
    shutil.copytree(explained_run, tmp_path, dirs_exist_ok=True)  # the first run's files
    assert (tmp_path / "rules.txt").exists() and (tmp_path / "importance.csv").exists()
    assert run_main("--env", "CartPole-v0", *TINY_FLAGS, "--seed", "7", "--out", str(tmp_path)).returncode == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.zip", "commands.csv", "curve.csv", "result.json"]


@pytest.mark.parametrize("name", ["rf", "et", "adaboost", "adaboost-samme", "nn"])
def test_the_fast_path_and_the_models_own_predict_proba_agree_on_nan_and_infinite_inputs(name, trained):
    agent = trained(learner=name, iterations=1)
    X = np.random.default_rng(0).normal(size=(6, 6))
    X[0, 2], X[3, 5] = np.nan, np.inf
    fast = udrl.acting_policy(agent.model)
    assert fast is not agent.model
    try:
        expected = agent.model.predict_proba(X)
    except ValueError as refused:
        with pytest.raises(ValueError, match=re.escape(str(refused).split(".")[0])):
            fast.predict_proba(X)
    else:
        assert np.array_equal(fast.predict_proba(X), expected)


def test_main_called_from_a_script_puts_its_threads_and_omp_num_threads_back(monkeypatch):
    from threadpoolctl import threadpool_info, threadpool_limits

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)  # a script's, not a test process's (one_thread_per_process)
    with threadpool_limits(2):
        before = {i["filepath"]: i["num_threads"] for i in threadpool_info()}
        assert run_main("--env", "CartPole-v0", *TINY_FLAGS, "--quiet").returncode == 0
        assert "OMP_NUM_THREADS" not in os.environ
        assert {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["filepath"] in before} == before


def test_a_learner_no_worker_can_import_runs_its_grid_here_and_says_so_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(udrl.LEARNERS, "lambda", (lambda: DecisionTreeClassifier(max_depth=3), "a lambda"))
    udrl.run_grid(tiny(iterations=2), ["CartPole-v0"], ["lambda"], [1, 2], str(tmp_path), jobs=2, quiet=False)
    said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("note:")]
    assert said == [
        "note: learner 'lambda' is a lambda, a local function or defined in a notebook, which worker processes "
        "cannot import: the grid runs here, one run at a time"
    ]
    assert len(list(tmp_path.glob("CartPole-v0/lambda/seed*/result.json"))) == 2


def test_a_learner_defined_in_a_notebook_cell_is_not_taken_as_importable_by_a_worker(monkeypatch):
    import types

    def make():
        return DecisionTreeClassifier()

    make.__module__, make.__qualname__ = "__main__", "make"  # as a notebook cell's def is
    monkeypatch.setitem(sys.modules, "__main__", types.ModuleType("__main__"))  # a kernel's: no file to import
    assert not udrl.importable(udrl.Learner(make, "a notebook's"))
    assert udrl.importable(udrl.Learner(functools.partial(DecisionTreeClassifier, max_depth=2), "a partial"))
    assert udrl.importable(udrl.LEARNERS["rf"]) and not udrl.importable(udrl.Learner(lambda: None, "a lambda"))


def test_a_refusal_after_the_version_note_is_still_one_line_and_the_note_escapes_the_path(tmp_path):
    older = with_meta(lambda m: m["versions"].update({"scikit-learn": "0.1"}))
    backless = with_meta(lambda m: m.update(commands=[[1e6, 400.0]] * len(m["commands"])))
    (tmp_path / "agent.zip").write_bytes(backless(older(real_agent("knn", "Acrobot-v1"))))
    done = run_main("--load", str(tmp_path / "agent.zip"), "--eval-episodes", "2")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "do not back" in done.stderr, done.stderr
    odd = tmp_path / "a\x1b[31mred\x07.zip"
    odd.write_bytes(older(real_agent("knn", "Acrobot-v1")))
    done = run_main("--load", str(odd), "--eval-episodes", "2")
    assert done.returncode == 0 and "was saved with scikit-learn 0.1" in done.stderr and "\x1b" not in done.stderr


@pytest.mark.skipif(not Path("/proc/self/mem").exists(), reason="Linux's /proc")
def test_a_file_that_cannot_be_read_is_one_line(tmp_path):
    (tmp_path / "agent.zip").symlink_to("/proc/self/mem")  # a regular file to fstat, an error to read
    done = run_main("--load", str(tmp_path / "agent.zip"))
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "it cannot be read" in done.stderr


def test_grading_goes_on_past_a_file_that_fails_in_any_way_and_names_it(tmp_path, monkeypatch):
    for name in ("a", "b", "c"):
        (tmp_path / f"{name}.zip").write_bytes(real_agent("knn"))
    graded_command = udrl.graded_command

    def failing(agent, path):
        if Path(path).name == "b.zip":
            raise RuntimeError("a library's own error")
        return graded_command(agent, path)

    monkeypatch.setattr(udrl, "graded_command", failing)
    done = run_main("--load", str(tmp_path), "--eval-episodes", "2", "--out", str(tmp_path / "grades"))
    assert done.returncode == 2 and f"{tmp_path / 'b.zip'}: refused: it failed (RuntimeError)" in done.stdout
    with open(tmp_path / "grades" / "grades.csv", newline="", encoding="utf-8") as f:
        assert [bool(r["refused"]) for r in csv.DictReader(f)] == [False, True, False]


# --- Benchmark (not a test: pytest -m bench -s prints it) ---------------------------------


def say(*text, **options):
    """print, for a benchmark: to the terminal's stderr, which `pytest -m bench -s` shows even
    when the tests run in parallel worker processes (their stdout is not shown)."""
    print(*text, **options, file=sys.__stderr__, flush=True)


@pytest.mark.bench
def test_benchmark_acting_against_physics_on_cartpole():
    """Per learner, on CartPole-v0 after 20 iterations of training: milliseconds per lockstep
    step of 15 environments for scikit-learn's predict_proba, for the fast path, and for the
    environments' own steps; medians over every lockstep step of 10 batches of episodes."""
    udrl.limit_threads()
    say("\nlearner         sklearn ms/step   fast ms/step   env ms/step   sklearn/env   fast/env")
    for name in udrl.LEARNERS:
        agent = udrl.train(udrl.Agent(udrl.Settings(env="CartPole-v0", learner=name, iterations=20, seed=0)))
        fast, timings = udrl.acting_policy(agent.model), {"sklearn": [], "fast": [], "env": []}
        rng = np.random.default_rng(1)
        envs = udrl.make_envs("CartPole-v0", 15, rng)
        for _ in range(10):
            obs = [env.reset(seed=int(rng.integers(2**31)))[0] for env in envs]
            running, d = list(range(15)), np.full(15, 200.0)
            while running:
                X = udrl.behaviour_inputs([obs[i] for i in running], d[running], d[running], agent.settings.scales)
                for label, policy in (("sklearn", agent.model), ("fast", fast)):
                    start = time.perf_counter()
                    actions = udrl.greedy_actions(policy, X)
                    timings[label].append(time.perf_counter() - start)
                start = time.perf_counter()
                still = []
                for i, a in zip(running, actions, strict=True):
                    obs[i], _, terminated, truncated, _ = envs[i].step(int(a))
                    if not (terminated or truncated):
                        still.append(i)
                timings["env"].append(time.perf_counter() - start)
                running = still
        ms = {k: 1000 * float(np.median(v)) for k, v in timings.items()}
        say(
            f"{name:15s} {ms['sklearn']:15.3f} {ms['fast']:14.3f} {ms['env']:13.3f} "
            f"{ms['sklearn'] / ms['env']:13.1f} {ms['fast'] / ms['env']:10.1f}"
        )


@pytest.mark.bench
def test_benchmark_the_networks_step_with_and_without_partial_fits_checks():
    """Microseconds per Adam step on udrl's minibatch (256 rows of CartPole inputs): partial_fit,
    which checks the table as scikit-learn does, against adam_step, which fit_behaviour calls
    on its own tables; medians of 5 repeats of 300 steps."""
    udrl.limit_threads()
    X, y = udrl.training_table(random_buffer(n=256).episodes, (0.02, 0.02), np.random.default_rng(0))
    model = udrl.TorchBehaviour(n_actions=2).partial_fit(X, y)
    micro = {}
    for label, step in (("partial_fit", model.partial_fit), ("adam_step", model.adam_step)):
        repeats = []
        for _ in range(5):
            start = time.perf_counter()
            for _ in range(300):
                step(X, y)
            repeats.append((time.perf_counter() - start) / 300 * 1e6)
        micro[label] = float(np.median(repeats))
    say(f"\nAdam step: partial_fit {micro['partial_fit']:.0f} us, adam_step {micro['adam_step']:.0f} us", end="")
    say(f", ratio {micro['partial_fit'] / micro['adam_step']:.2f}")


@pytest.mark.bench
def test_benchmark_the_agent_file_against_a_pickle_of_the_same_agent(tmp_path):
    """Per learner, on CartPole-v0 after 20 iterations (seed 0): the size of agent.zip (data:
    JSON, arrays, skops, tensors) and of a pickle of the same agent (the format before), and
    the milliseconds each takes to write and to read; medians of 5."""
    udrl.limit_threads()
    say("\nlearner         zip kB  pickle kB   zip save ms  pickle save ms   zip load ms  pickle load ms")
    for name in udrl.LEARNERS:
        agent = udrl.train(udrl.Agent(udrl.Settings(env="CartPole-v0", learner=name, iterations=20, seed=0)))
        ms = collections.defaultdict(list)
        for _ in range(5):
            for label, save, load in (
                ("zip", udrl.agent_bytes, lambda: udrl.load_agent(tmp_path / "agent.zip", quiet=True)),
                (
                    "pickle",
                    lambda a: pickle.dumps({"agent": a}),
                    lambda: pickle.loads((tmp_path / "a.pkl").read_bytes()),
                ),
            ):
                start = time.perf_counter()
                data = save(agent)
                ms[label, "save"].append(1000 * (time.perf_counter() - start))
                (tmp_path / ("agent.zip" if label == "zip" else "a.pkl")).write_bytes(data)
                start = time.perf_counter()
                load()
                ms[label, "load"].append(1000 * (time.perf_counter() - start))
                ms[label, "kB"] = [len(data) / 1000]
        m = {key: float(np.median(v)) for key, v in ms.items()}
        say(
            f"{name:15s} {m['zip', 'kB']:6.0f} {m['pickle', 'kB']:10.0f} {m['zip', 'save']:13.1f} "
            f"{m['pickle', 'save']:15.1f} {m['zip', 'load']:13.1f} {m['pickle', 'load']:15.1f}"
        )


@pytest.mark.bench
def test_benchmark_the_quick_start_and_where_its_time_goes():
    """The quick start, `python udrl.py --env CartPole-v1 --learner rf` (seed 42), and the paper's
    CartPole-v0 with rf: each report, with the run's own time breakdown (about two minutes each
    on an idle 2-core machine), and the run's wall time as a multiple of the seconds that the
    environment's own physics took in it: a ratio that does not depend on the machine's speed."""
    udrl.limit_threads()
    for env in ("CartPole-v1", "CartPole-v0"):
        result = udrl.run_one(udrl.Settings(env=env, learner="rf"), None, quiet=True)
        ratio = result["total_seconds"] / result["env_seconds"]
        say("\n" + udrl.report(result))
        say(f"{env} rf: the run's wall time is {ratio:.1f} x its environment seconds")


@pytest.mark.bench
def test_benchmark_rules_distilled_from_rf_on_cartpole_and_acrobot():
    """CartPole-v0 rf seed 42 and Acrobot-v1 rf seed 44 (the paper's Acrobot command is seed
    44's), trained at the defaults: the rules' depth table for depths 1-6 (return, agreement,
    obedience error beside the agent's), the seconds rules_table took per depth, and the depth
    that --rules prints (chosen_depth). Goals: on CartPole-v0 a chosen depth of at most 4 that
    reads the command, with an obedience error at most 5 above the agent's; a few seconds a depth."""
    udrl.limit_threads()
    for env, seed in (("CartPole-v0", 42), ("Acrobot-v1", 44)):
        agent = udrl.train(udrl.Agent(udrl.Settings(env=env, learner="rf", seed=seed)))
        start = time.perf_counter()
        rows, trees = udrl.rules_table(agent, range(1, 7))
        per_depth = (time.perf_counter() - start) / 6
        say(f"\n{env} rf seed {seed}: the agent's evaluation {rows[0]['agent_return_mean']:.2f}, obedience error")
        say(f"{rows[0]['agent_obedience_error']:.1f}; rules_table {per_depth:.1f} s per depth")
        say("depth  leaves  return mean +- std   agreement (rules' states, agent's)   obedience error  reads d_r/d_h")
        names = udrl.feature_names(env, trees[0].n_features_in_ - 2)
        for r, tree in zip(rows, trees, strict=True):
            reads = bool(udrl.command_entries(udrl.merged_rules(tree), names))
            say(
                f"{r['depth']:5d} {r['leaves']:7d} {r['return_mean']:9.2f} +- {r['return_std']:6.2f}"
                f" {r['agreement_on_rules_states']:16.3f} {r['agreement_on_agent_states']:10.3f}"
                f" {r['obedience_error']:22.1f}  {'yes' if reads else 'no'}"
            )
        k = udrl.chosen_index(rows)
        chosen = rows[k]
        say(
            f"chosen: depth {chosen['depth']}, return {chosen['return_mean']:.2f} "
            f"(agent {chosen['agent_return_mean']:.2f}), "
            f"obedience error {chosen['obedience_error']:.1f} (agent {chosen['agent_obedience_error']:.1f}), "
            f"keeps both: {udrl.keeps_return(chosen) and udrl.keeps_command(chosen)}"
        )


# --- Sections 1-13 shorter, with the same behaviour ---------------------------------------


def test_an_agent_names_its_learner_as_registered_when_made_and_keeps_the_settings_left_at_none():
    agent = udrl.Agent(udrl.Settings(learner="XGBoost"))
    assert agent.settings.learner == "gb" and agent.settings.warm_up is None and agent.settings.exploration is None
    assert dataclasses.replace(agent, model=None).settings == agent.settings
    with pytest.raises(udrl.UdrlError, match="unknown learner 'svm'"):
        udrl.Agent(udrl.Settings(learner="svm"))


def test_a_buffer_given_episodes_together_keeps_what_it_keeps_given_them_one_by_one():
    rng = np.random.default_rng(0)
    episodes = [episode(rng.integers(0, 3, size=int(rng.integers(1, 6))).tolist()) for _ in range(40)]
    one_by_one, together = udrl.ReplayBuffer(7), udrl.ReplayBuffer(7)
    for e in episodes:
        one_by_one.add(e)
    together.add(*episodes[:15])
    together.add(*episodes[15:])
    assert [id(e) for e in together.episodes] == [id(e) for e in one_by_one.episodes]


# --- Where does it fail: the start map ----------------------------------------------------


def constant_agent(env_id: str, action: int) -> "udrl.Agent":
    """An agent that takes `action` whatever it sees: a tree fitted on one row (it reads unscaled inputs, as rules).
    Its episodes end at 60 steps (max_steps): Acrobot's time limit comes soon."""
    with contextlib.closing(udrl.make_env(env_id)) as env:
        n_inputs = gym.spaces.flatdim(env.observation_space) + 2
    tree = DecisionTreeClassifier().fit(np.zeros((1, n_inputs)), [action])
    settings = udrl.Settings(env=env_id, eval_command=(-60.0, 60.0), return_scale=1.0, horizon_scale=1.0, max_steps=60)
    return udrl.Agent(settings, model=tree, policy=tree)


@pytest.mark.parametrize(("env_id", "failure"), [("CartPole-v0", "pole angle"), ("Acrobot-v1", "limit")])
def test_start_map_of_a_constant_policy_fails_from_every_start_and_its_printed_counts_are_the_csvs_rows(
    env_id, failure, tmp_path, monkeypatch
):
    monkeypatch.setattr(udrl, "MAP_POINTS", 2)  # 2 ** 4 = 16 starts a box
    agent = constant_agent(env_id, 0)  # CartPole: always push left; Acrobot: always torque -1
    lines = udrl.map_and_report(agent, agent.model, tmp_path, quiet=True)  # the same tree mapped as "its rules" too
    with (tmp_path / "map.csv").open(encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    success = "limit" if env_id.startswith("CartPole") else "line"
    assert {r["ended"] for r in rows} == {failure} and len(rows) == 2 * 2 * 16
    for line in lines[:-1]:  # "reset box (+-0.05 each input), the agent: 0 of 16 starts reach the limit (failed: ...)"
        box, policy, reached, total = re.fullmatch(
            r"(.+) \(.+\), (.+): (\d+) of (\d+) starts reach the \w+.*", line
        ).groups()
        mine = [r for r in rows if (r["box"], r["policy"]) == (box, policy)]
        assert int(total) == len(mine) == 16 and int(reached) == sum(r["ended"] == success for r in mine) == 0
        assert f"(failed: {failure} 16)" in line
    assert {(r["box"], r["policy"]) for r in rows} == {
        (b, p) for b in ("reset box", "4x box") for p in ("the agent", "the depth-0 rules")
    }
    from PIL import Image

    assert Image.open(tmp_path / "map.png").size == (1280, 720)  # two policies side by side, on a slide


@pytest.mark.parametrize("name", ["CartPole-v0-rf-seed42", "Acrobot-v1-rf-seed44"])
def test_a_start_equal_to_resets_state_plays_the_agents_own_episode_from_that_reset_step_for_step(name):
    agent = udrl.load_agent(HERE / "results" / "agents" / name / "agent.zip", quiet=True)
    env_id = agent.settings.env
    rng = np.random.default_rng(3)  # greedy_episodes(seed=3): make_envs draws one integer, then the reset's seed
    rng.integers(2**31)
    seed = int(rng.integers(2**31))
    (own,) = udrl.greedy_episodes(agent, udrl.evaluation_command(agent), 1, seed=3)
    with contextlib.closing(udrl.make_env(env_id)) as env:
        observation, _ = env.reset(seed=seed)
        state = env.unwrapped.state.astype(np.float64)
    starts, episodes, ended = udrl.start_map(agent, (state, state + 0.01), 2)  # the grid's first start: the state
    assert np.array_equal(starts[0], state) and np.array_equal(episodes[0].states[0], observation)
    for key in ("states", "actions", "rewards"):
        assert np.array_equal(getattr(episodes[0], key), getattr(own, key))
    ends = ["limit"] if len(own) == gym.spec(env_id).max_episode_steps else ["pole angle", "cart position", "line"]
    assert ended[0] in ends


def test_the_maps_figure_fits_a_slide_1280_px_wide_with_no_text_under_12_pt():
    from matplotlib.text import Text

    agent, box = constant_agent("CartPole-v0", 1), (np.full(4, -0.05), np.full(4, 0.05))
    maps = {("reset box", "the agent"): udrl.start_map(agent, box, 2)}
    fig = udrl.map_figure("CartPole-v0", maps, 200)
    assert fig.get_figwidth() * fig.dpi <= 1280 and fig.get_figheight() * fig.dpi <= 720
    sizes = [t.get_fontsize() for t in fig.findobj(Text) if t.get_text()]
    assert len(sizes) > 10 and min(sizes) >= 12


def test_map_refuses_an_environment_whose_start_state_cannot_be_set_in_one_line_before_training(tmp_path, capsys):
    assert udrl.main(["--env", "LunarLander-v3", "--map"]) == 2
    said = capsys.readouterr().err
    assert said.count("\n") == 1 and "LunarLander-v3's start state cannot be set" in said
    with pytest.raises(udrl.UdrlError, match="start state cannot be set"):
        udrl.start_map(udrl.Agent(udrl.Settings(env="MountainCar-v0")), (np.zeros(2), np.ones(2)), 2)
    assert udrl.main(["--load", str(COMMITTED_AGENTS[0]), str(COMMITTED_AGENTS[1]), "--map"]) == 2
    assert udrl.main(["--seeds", "2", "--map", "--out", str(tmp_path)]) == 2
    several, grid = capsys.readouterr().err.splitlines()
    assert "--map inspect one agent: give --load one file" in several and "--map maps one run" in grid


def test_map_with_load_and_rules_maps_the_chosen_rules_beside_the_agent_and_a_run_maps_its_agent(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(udrl, "MAP_POINTS", 2)
    rules = constant_agent("CartPole-v0", 1).model  # as if --rules chose it: distilling is tested in its own tests
    rules.max_depth = 2  # distilled at depth 2, it grew no split: named as rules.txt names it, depth 2
    monkeypatch.setattr(udrl, "distill_and_report", lambda agent, depths, out, quiet: ([], rules))
    path = HERE / "results" / "agents" / "CartPole-v0-rf-seed42" / "agent.zip"
    argv = ["--load", str(path), "--eval-episodes", "2", "--rules", "2", "--map", "--out", str(tmp_path / "load")]
    assert udrl.main(argv) == 0
    printed = capsys.readouterr().out
    assert "4x box (+-0.2 each input), the depth-2 rules: 0 of 16 starts reach the limit" in printed
    with (tmp_path / "load" / "map.csv").open(encoding="utf-8") as f:
        assert {r["policy"] for r in csv.DictReader(f)} == {"the agent", "the depth-2 rules"}
    udrl.run_one(tiny(iterations=1, eval_episodes=1), None, quiet=False, mapped=True)  # without --out: no files
    printed = capsys.readouterr().out
    assert "reset box (+-0.05 each input), the agent: " in printed and "rules" not in printed.split("reset box")[-1]
    assert "mapped 2 x 16 starts in " in printed and "wrote" not in printed


# --- One run per --out at a time, and no .lock left behind -------------------------------

HOLD_LOCK = "import sys, filelock; held = filelock.FileLock(sys.argv[1]); held.acquire(); print('held'); input()"


def test_a_run_or_load_into_an_out_another_run_is_writing_is_one_line_and_a_killed_ones_lock_blocks_nothing(tmp_path):
    out, run = tmp_path / "run", ["--env", "CartPole-v0", "--learner", "knn", *TINY_FLAGS]
    assert run_main(*run, "--out", str(out)).returncode == 0
    first = {p.name: p.read_bytes() for p in out.iterdir()}  # the first run's files, as it wrote them
    holder = subprocess.Popen(  # the first run, still writing: it holds out's lock
        [sys.executable, "-c", HOLD_LOCK, str(out / ".lock")],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        encoding="utf-8",
    )
    try:
        assert holder.stdout.readline() == "held\n"
        for flags in ([*run, "--seed", "7"], ["--load", str(out / "agent.zip"), "--eval-episodes", "2"]):
            done = run_main(*flags, "--out", str(out))
            said = f"udrl.py: error: --out {out}: another run is writing there (it holds {out / '.lock'}); wait for it"
            assert done.returncode == 2 and done.stderr.count("\n") == 1 and done.stderr.startswith(said), done.stderr
            assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != ".lock"} == first  # nothing overwritten
    finally:
        holder.kill()  # killed outright: the system releases its lock, its file stays
        holder.wait()
    assert (out / ".lock").exists()
    assert run_main(*run, "--seed", "7", "--out", str(out)).returncode == 0
    assert json.loads(read(out / "result.json"))["seed"] == 7 and not (out / ".lock").exists()


def test_no_lock_file_is_left_under_out_after_a_run_a_grid_a_refused_load_an_error_or_ctrl_c(tmp_path, monkeypatch):
    run = ["--env", "CartPole-v0", "--learner", "knn", *TINY_FLAGS]
    assert run_main(*run, "--out", str(tmp_path / "run")).returncode == 0
    assert run_main(*PORTABLE_GRID, "--jobs", "1", "--out", str(tmp_path / "grid")).returncode == 0
    (tmp_path / "bad.zip").write_bytes(b"not a zip")
    assert run_main("--load", str(tmp_path / "bad.zip"), "--out", str(tmp_path / "load")).returncode == 2
    for name, failure in (("error", RuntimeError("a bug")), ("ctrl-c", KeyboardInterrupt())):
        monkeypatch.setattr(udrl, "evaluate", lambda *args, failure=failure: (_ for _ in ()).throw(failure))
        with contextlib.suppress(RuntimeError):
            run_main(*run, "--out", str(tmp_path / name))
        with contextlib.suppress(RuntimeError):  # a grid of one process: its runs fail here
            run_main(*PORTABLE_GRID, "--jobs", "1", "--out", str(tmp_path / f"{name}-grid"))
    assert (tmp_path / "grid/CartPole-v0/knn/seed43/result.json").exists() and (tmp_path / "ctrl-c/curve.csv").exists()
    assert not list(tmp_path.rglob(".lock"))


# --- The class kit: the students' copy, slide-size figures, the handout, the quoted numbers ---------------

SLIDE_PX = 1280  # a 16:9 slide's width at 96 px per inch (13.33 in): every figure fits it
SMALLEST_TEXT_PX = 16  # 12 pt at 96 px per inch


def tutorial_cells() -> list[dict]:
    return json.loads(read(HERE / "tutorial.ipynb"))["cells"]


def tags(cell: dict) -> list[str]:
    return cell.get("metadata", {}).get("tags", [])


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) of a PNG or a GIF, from its header."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert data[:3] == b"GIF", data[:8]
    return int.from_bytes(data[6:8], "little"), int.from_bytes(data[8:10], "little")


def students_copy(tmp_path: Path) -> tuple[str, dict]:
    """The README's command for the students' copy, run on a copy of the tutorial: the command and what it wrote."""
    import shlex

    (command,) = re.findall(r"`(jupyter nbconvert tutorial\.ipynb [^`]+)`", read(HERE / "README.md"))
    (tmp_path / "tutorial.ipynb").write_bytes((HERE / "tutorial.ipynb").read_bytes())
    args = shlex.split(command)[2:]  # `jupyter nbconvert ...` is `python -m nbconvert ...`
    done = subprocess.run(
        [sys.executable, "-m", "nbconvert", *args], cwd=tmp_path, capture_output=True, encoding="utf-8", timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return command, json.loads(read(tmp_path / "tutorial-student.ipynb"))


@TUTORIAL
def test_the_students_copy_is_the_tutorial_without_its_solutions_each_exercise_with_a_hint_and_an_empty_cell(tmp_path):
    pytest.importorskip("nbconvert", reason="the class extra: pip install '.[class]'")
    command, student = students_copy(tmp_path)
    assert " ".join(command.split()) in " ".join("".join(tutorial_cells()[0]["source"]).split())  # its top says it
    cells = tutorial_cells()
    solutions = [c for c in cells if "solution" in tags(c)]
    assert len(solutions) == 20 and {c["cell_type"] for c in solutions} == {"code", "markdown"}
    kept = [(c["cell_type"], "".join(c["source"])) for c in cells if "solution" not in tags(c)]
    assert [(c["cell_type"], "".join(c["source"])) for c in student["cells"]] == kept  # cell for cell, in order
    assert not [c for c in student["cells"] if "solution" in tags(c) or 'timed("exercise' in "".join(c["source"])]
    exercises = [k for k, c in enumerate(student["cells"]) if "exercise" in tags(c)]
    assert len(exercises) == 10
    for n, k in enumerate(exercises, 1):
        text, hint, answer = ("".join(c["source"]) for c in student["cells"][k : k + 3])
        assert re.match(rf"{n}\. \*\*", text) and text.count("\n") >= 1
        assert re.search(r"\(your working time, an estimate: about \d+ min; its solution ran in \w+\)", text)
        assert hint.startswith("**Hint.** ") and "hint" in tags(student["cells"][k + 1])
        assert student["cells"][k + 2]["cell_type"] == "code" and answer == ""
    # up to its first exercise the students' copy is the tutorial, cell for cell, untagged: the tutorial's quick
    # run (test_the_tutorial_runs_top_to_bottom_with_a_quick_budget) runs those very cells
    assert not [c for c in cells[: cells.index(next(c for c in cells if "exercise" in tags(c)))] if tags(c)]


def test_the_hosted_start_does_nothing_in_a_checkout_and_says_in_one_line_what_a_hosted_notebook_needs(
    tmp_path, monkeypatch
):
    import types

    (cell,) = [c for c in tutorial_cells() if c["cell_type"] == "code"][:1]
    code = "".join(cell["source"])
    assert "REPOSITORY" in code and "requirements.txt" in code
    monkeypatch.setattr(subprocess, "run", lambda *a, **k: pytest.fail(f"ran {a}"))
    monkeypatch.chdir(HERE)
    exec(compile(code, "tutorial.ipynb", "exec"), {})  # a checkout: nothing run, nothing changed
    assert Path.cwd() == HERE
    monkeypatch.setitem(sys.modules, "google.colab", types.ModuleType("google.colab"))  # a hosted notebook
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stopped:
        exec(compile(code, "tutorial.ipynb", "exec"), {})
    assert "set REPOSITORY" in str(stopped.value) and "\n" not in str(stopped.value)


def test_the_committed_figures_fit_a_slide_and_their_code_writes_no_text_below_12_pt(tmp_path, monkeypatch):
    from matplotlib.figure import Figure
    from matplotlib.text import Text
    from PIL import Image

    pngs = sorted((HERE / "results").rglob("*.png"))
    assert len(pngs) >= 12 and {Image.open(p).size for p in pngs} == {(SLIDE_PX, 720)}
    gif = Image.open(HERE / "results" / "agents" / "CartPole-v1-rf-seed44" / "watch.gif")
    assert 600 <= gif.size[0] <= SLIDE_PX
    drawn = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: (drawn.append(fig), save(fig, *a, **k))[1])
    udrl.plot_curves("CartPole-v0", {"rf": np.array([[1.0, 2.0, 3.0]] * 2)}, tmp_path / "c.png")
    agent = hand_written_agent(balance, buffer=random_buffer())
    agent.settings.max_steps = 6
    udrl.watch_it_decide(agent, udrl.distill(agent, depth=2, rounds=1, episodes_per_round=2), tmp_path / "w.gif")
    for fig in {id(f): f for f in drawn}.values():
        width = fig.get_figwidth() * fig.dpi
        texts = [t for t in fig.findobj(Text) if t.get_text().strip() and t.get_visible()]
        assert width <= SLIDE_PX and texts
        assert min(t.get_fontsize() * fig.dpi / 72 for t in texts) >= SMALLEST_TEXT_PX


@TUTORIAL
def test_every_figure_the_tutorial_shows_fits_a_slide_with_its_text_at_12_pt_or_more():
    import base64

    cells = tutorial_cells()
    shown = [
        image_size(base64.b64decode(o["data"][kind]))
        for c in cells
        if c["cell_type"] == "code"
        for o in c["outputs"]
        for kind in ("image/png", "image/gif")
        if kind in o.get("data", {})
    ]
    assert len(shown) >= 12 and all(500 <= w <= SLIDE_PX for w, _ in shown), shown
    code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    assert re.search(r'"font\.size": (\d+)', code) and int(re.search(r'"font\.size": (\d+)', code)[1]) >= 12
    assert int(re.search(r'"legend\.fontsize": (\d+)', code)[1]) >= 12 and '"figure.dpi": 100' in code
    assert all(int(size) >= 12 for size in re.findall(r"fontsize=(\d+)", code))  # no smaller text anywhere
    assert not re.search(r"fontsize=[\"']", code) and not re.search(r"Image\([^)]*width=", code)


def test_the_readme_and_results_readme_stay_within_their_budgets_and_the_handout_on_one_page():
    assert len(read(HERE / "README.md")) <= 12_000 and len(read(HERE / "results" / "README.md")) <= 30_000
    handout = read(HERE / "docs" / "handout.md")
    assert len(handout) <= 4_000 and len(handout.splitlines()) <= 55
    assert max(len(line) for line in handout.splitlines()) <= 100
    accepted = set(re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", udrl.build_parser().format_help()))
    commands = re.findall(r"`python udrl\.py ([^`]+)`", handout)
    assert len(commands) == 2 and set(re.findall(r"--[a-z][a-z-]*", " ".join(commands))) <= accepted
    assert "jupyter notebook tutorial-student.ipynb" in handout


def test_the_training_returns_that_results_readme_quotes_are_the_committed_curves_last_50_iterations():
    text = " ".join(read(HERE / "results" / "README.md").split())
    quoted = text.split("**Training curves against the paper's reading of its Figure 3**")[1]
    for env, part in (("CartPole-v0", quoted.split("CartPole-v0 ")[1]), ("Acrobot-v1", quoted.split("Acrobot-v1 ")[1])):
        with open(HERE / "results" / f"{env}.csv", newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        said = re.findall(r"\b(nn|rf|et|adaboost|gb|knn) (-?\d+\.\d)\b", part.split("(")[0])
        assert len(said) >= 3
        for learner, value in said:
            assert f"{np.mean([float(r[f'{learner}_mean']) for r in rows[-50:]]):.1f}" == value, (env, learner)


@TUTORIAL
def test_the_importances_that_results_readme_quotes_are_the_ones_the_tutorial_printed_for_the_committed_agent():
    printed = "".join("".join(o.get("text", "")) for c in tutorial_cells() for o in c.get("outputs", []))
    by_path = dict(re.findall(r"(\w+) (\d\.\d{4})", printed.split("over the episode: ")[1].split("\n")[0]))
    shuffled = printed.split("accuracy drop when shuffled: ")[1].split("\n")[0]
    by_permutation = dict(re.findall(r"(\w+) (\d\.\d{4}) ±", shuffled))
    assert len(by_path) == len(by_permutation) == 6
    text = " ".join(read(HERE / "results" / "README.md").split()).split("## The importances and obedience")[1]
    assert "--load results/agents/CartPole-v0-rf-seed42/agent.zip --explain" in text
    per_state, permutation = text.split("By permutation: ")
    assert dict(re.findall(r"(\w+) (\d\.\d{4})", per_state.split("Per state")[1])) == by_path
    assert dict(re.findall(r"(\w+) (\d\.\d{4})", permutation.split(". ")[0])) == by_permutation
    paragraph = markdown_of_the_tutorial().split("**Two importances, two questions.**")[1].split("\n\n")[0]
    quoted = re.findall(r"\d\.\d{4}", paragraph)
    assert len(quoted) >= 8 and set(quoted) <= {*by_path.values(), *by_permutation.values()}


@TUTORIAL
def test_the_readme_says_where_the_animations_episode_ends_as_the_tutorial_printed_it():
    printed = "".join("".join(o.get("text", "")) for c in tutorial_cells() for o in c.get("outputs", []))
    (steps,) = re.findall(r"the episode lasts (\d+) steps", printed)
    assert f"fails at step {steps} of 500: the cart leaves the track" in " ".join(read(HERE / "README.md").split())
    assert re.search(r"at its last step the cart is at x = -?2\.\d+ \(the track ends at ±2\.4\)", printed)
    assert re.search(r"the rules read: [^;]*; never: x, x_dot", printed)


@TUTORIAL
def test_the_authors_statistic_has_one_wording_and_the_papers_d_t_is_mapped_to_d_h():
    key = " ".join(udrl.SUMMARY_KEY.split())
    wording = key.split("authors' statistic: ")[1].split(". ✓")[0]  # as the authors' scripts computed Table 4: ...
    assert wording.startswith("as the authors' scripts computed Table 4: on CartPole the median of the seeds' means")
    readme = " ".join(read(HERE / "README.md").split())
    assert f"**the authors' statistic** ({wording})" in readme
    tutorial = " ".join(markdown_of_the_tutorial().split())
    assert "composite score" not in tutorial and "key under the table" in tutorial  # summary.md's key says it
    assert "The paper writes the desired horizon `d_t`; here it is `d_h`." in readme
    assert "The paper writes the desired horizon $d_t$; udrl writes it $d_h$" in tutorial
