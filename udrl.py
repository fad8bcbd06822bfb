"""Upside-Down Reinforcement Learning (UDRL) with interpretable behaviour functions.

A reference implementation, for teaching, of "Upside-Down Reinforcement Learning for More Interpretable Optimal
Control" (Cardenas-Cartagena, Falzari, Zullich, Sabatelli).

UDRL turns reinforcement learning into supervised learning. The agent learns a *behaviour function* f(state, desired
return d_r, desired horizon d_h) -> action from its own episodes: "in this state, to collect d_r reward in d_h steps,
do this". Any classifier with scikit-learn's API can be f; the paper's point is that a random forest works about as
well as a neural network and can say which inputs it relied on.

The module reads in the order of the paper's Algorithm 1 (Appendix), then what surrounds it:

    1. Settings                      the protocol's hyperparameters, one place
    2. Episodes and the buffer       M: the highest-return episodes seen so far
    3. SampleCommands                exploratory commands (d_r, d_h) from the best episodes
    4. Train                         the supervised table, and refitting f on it
    5. CollectEpisode                acting with f (epsilon-greedy or sampled), episodes in lockstep
    6. The learner registry          the behaviour functions, by name, and what acts for each
    7. The training loop             warm-up, then refit / sample / collect, repeated
    8. Evaluation                    greedy episodes with one fixed command (paper Table 3)
       -- the algorithm ends here: it names nothing below; 9-11 add to LEARNERS and FASTER_POLICIES --
    9. The network                   the `nn` behaviour function (PyTorch), a scikit-learn classifier
   10. SAMME.R                       AdaBoost as the paper ran it (scikit-learn has removed it)
   11. Acting faster                 forests' probabilities without a Python call per tree
   12. Why did it act?               per-state importance, and does the agent obey its command
   13. The policy in a few rules     any agent distilled into one small decision tree (DAgger)
   14. Where does it fail            the agent and its rules played from every start of a grid (--map)
   15. Saving and loading            one file per trained agent
   16. One run, start to finish      train, evaluate, report, write the run's files
   17. The comparison               the paper's grid, and the authors' cross-evaluation (Table 4)
   18. The command line              python udrl.py --env CartPole-v1 --learner rf (--help: the flags)
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import contextlib
import csv
import dataclasses
import errno
import functools
import importlib.metadata
import io
import json
import math
import multiprocessing
import os
import platform
import re
import secrets
import stat
import sys
import tempfile
import time
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import scipy.sparse
import scipy.special
import sklearn
import sklearn.utils
from filelock import FileLock, Timeout, UnixFileLock
from sklearn.base import BaseEstimator, ClassifierMixin, RegressorMixin
from sklearn.dummy import DummyClassifier
from sklearn.ensemble import (
    AdaBoostClassifier,
    ExtraTreesClassifier,
    GradientBoostingClassifier,
    RandomForestClassifier,
)
from sklearn.inspection import permutation_importance
from sklearn.neighbors import KNeighborsClassifier
from sklearn.tree import DecisionTreeClassifier
from sklearn.utils.multiclass import check_classification_targets
from sklearn.utils.validation import check_array, check_is_fitted, check_X_y
from threadpoolctl import threadpool_info, threadpool_limits


class UdrlError(Exception):
    """A user's mistake (bad flag, unknown environment, bad file): shown as one line."""


# =========================================================================================
# 1. Settings
# =========================================================================================


def setting(default, help: str, choices=None, metavar=None):
    """A Settings field: its default, and its command-line flag's help text (and choices)."""
    return field(default=default, metadata={"help": help, "choices": choices, "metavar": metavar})


@dataclass
class Settings:
    """Everything that defines a run (defaults: the paper's protocol), each field a command-line flag too (--warm-up for
    warm_up); one at None is the learner's own, which `resolved` fills in (train calls it, as must your own loop)."""

    env: str = setting("CartPole-v0", "Gymnasium environment id(s), discrete actions; the paper's is v0", metavar="ID")
    learner: str = setting("rf", "behaviour function(s): a name below, or 'all' (the paper's six)", metavar="NAME")
    seed: int = setting(42, "0 or more: one seed gives one run on the same kind of machine; --load: the evaluation's")
    iterations: int = setting(500, "refit / sample / collect rounds; the paper's '500 training episodes'")
    episodes_per_iter: int = setting(15, "exploratory episodes collected (in lockstep) per iteration")
    warm_up: int | None = setting(None, "random episodes before the first fit (default 50; 260 for nn, as the authors)")
    buffer_size: int = setting(700, "replay buffer: how many highest-return episodes it keeps")
    last_few: int = setting(75, "best episodes in the buffer that commands are sampled from (at most --buffer-size)")
    epsilon: float = setting(0.2, "chance of a random action in training (0..1; --exploration epsilon)", metavar="P")
    exploration: str | None = setting(
        None,
        "'epsilon' (random action with probability --epsilon) or 'sample' (draw from f's probabilities); "
        "default 'sample' for nn, as the authors' code, 'epsilon' for the rest",
        choices=("epsilon", "sample"),
    )
    commands: str = setting(
        "episode",
        "'episode' (each exploratory episode draws its own d_r, as the authors' code) or 'iteration' (one "
        "command shared by an iteration's episodes)",
        choices=("episode", "iteration"),
    )
    return_scale: float = setting(0.02, "d_r is multiplied by this before it enters f", metavar="X")
    horizon_scale: float = setting(0.02, "d_h is multiplied by this before it enters f", metavar="X")
    segments: str = setting(
        "trailing",
        "training rows of a refit: 'trailing' (one per episode, Algorithm 1) or 'all' (every segment); "
        "not for nn, which steps on minibatches of trailing segments",
        choices=("trailing", "all"),
    )
    nn_steps: int = setting(100, "nn (or any incremental f): Adam (partial_fit) steps per iteration")
    nn_batch: int = setting(256, "nn (or any incremental f): episodes per Adam step, one segment each")
    acting: str = setting(
        "fast",
        "what acts: 'fast' (f's probabilities, computed faster for forests, AdaBoost and nn: the same "
        "numbers) or 'model' (f's own predict_proba, slower: to step into it in a debugger)",
        choices=("fast", "model"),
    )
    max_steps: int | None = setting(None, "cap episodes at N steps (default: the environment's time limit, else 1000)")
    eval_episodes: int = setting(100, "greedy episodes in the final evaluation")
    eval_rule: str = setting(
        "script",
        "how the evaluation command is chosen (not on CartPole: max steps): 'script' (the authors' script, behind the "
        "paper's Table 3: the most common d_r and, apart, d_h of the last 100 iterations' episodes, cut to whole "
        "numbers) or 'text' (the paper's text: the most common command of the last 100 episodes)",
        choices=("script", "text"),
    )
    eval_command: tuple[float, float] | None = setting(None, "use this (d_r, d_h), not --eval-rule", metavar=("R", "H"))

    def __post_init__(self):  # a command given as a list (the command line, JSON) is kept as a tuple
        self.eval_command = None if self.eval_command is None else tuple(self.eval_command)

    @property
    def scales(self) -> tuple[float, float]:
        """(return_scale, horizon_scale): what d_r and d_h are multiplied by in f's input."""
        return self.return_scale, self.horizon_scale

    def check(self) -> Settings:
        """Raise UdrlError, naming the field and what it accepts, for any value no run can use (learner: resolved)."""

        def refuse(name, accepted, value):
            raise UdrlError(f"--{name.replace('_', '-')} must be {accepted}, got {value!r}")

        counts = ("iterations", "episodes_per_iter", "warm_up", "buffer_size", "last_few", "nn_steps", "nn_batch")
        for name in (*counts, "max_steps", "eval_episodes"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1):
                refuse(name, "a positive whole number", value)
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            refuse("seed", "a whole number, 0 or more", self.seed)
        if self.last_few > self.buffer_size:
            refuse("last_few", f"at most --buffer-size ({self.buffer_size}): set the two together", self.last_few)
        if not 0.0 <= self.epsilon <= 1.0:
            refuse("epsilon", "a probability between 0 and 1", self.epsilon)
        for name in ("return_scale", "horizon_scale"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                refuse(name, "a positive number", getattr(self, name))
        for f in dataclasses.fields(self):
            choices = f.metadata["choices"]
            allowed = choices if f.default is not None else (*(choices or ()), None)  # None: the learner's default
            if choices and getattr(self, f.name) not in allowed:
                refuse(f.name, " or ".join(repr(c) for c in choices), getattr(self, f.name))
        if (command := self.eval_command) is not None:
            if len(command) != 2 or not all(math.isfinite(v) for v in command) or command[1] < 1:
                refuse("eval_command", "two finite numbers R H with the horizon H at least 1", command)
        return self


# =========================================================================================
# 2. Episodes and the replay buffer M
# =========================================================================================


@dataclass(eq=False)  # compared by identity: `episode in buffer.episodes` asks "this very episode?"
class Episode:
    """One episode: states[t] (copies: see encode_state), actions[t] and rewards[t] for t = 0 .. T-1."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)

    @functools.cached_property
    def total_return(self) -> float:
        """Summed once, when first asked: the buffer sorts by it whenever episodes are added."""
        return float(self.rewards.sum())


class ReplayBuffer:
    """The memory M of Algorithm 1: the `capacity` highest-return episodes, not first-in first-out. A new episode enters
    only if it beats the worst one kept (on a tie the older stays), so the buffer only ever improves."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.episodes: list[Episode] = []  # sorted, best first

    def add(self, *episodes: Episode) -> None:
        self.episodes.extend(episodes)
        self.episodes.sort(key=lambda e: -e.total_return)  # stable: ties keep their order
        del self.episodes[self.capacity :]

    def best(self, k: int) -> list[Episode]:
        """GetBestEpisodes(M, k) of Algorithm 1."""
        return self.episodes[:k]

    def __len__(self) -> int:
        return len(self.episodes)


# =========================================================================================
# 3. SampleCommands
# =========================================================================================


def sample_commands(
    buffer: ReplayBuffer, last_few: int, n: int, rng: np.random.Generator, shared: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """SampleCommands(M) of Algorithm 1 for n episodes: among the `last_few` best episodes in the buffer (one at least),
    d_h is their mean length, d_r uniform in [R, R + sigma], the mean and standard deviation of their returns: asking
    for a little more than the best achieved drives improvement. One rng.uniform: a d_r per episode, or one (shared)."""
    best = buffer.best(last_few)
    returns = np.array([e.total_return for e in best])
    d_h = np.full(n, np.mean([len(e) for e in best]))
    d_r = rng.uniform(returns.mean(), returns.mean() + returns.std(), size=1 if shared else n)
    return np.repeat(d_r, n) if shared else d_r, d_h


# =========================================================================================
# 4. Train: the supervised table, and refitting f
# =========================================================================================


class Segment(NamedTuple):
    """One training row: in `state`, the agent collected d_r in d_h steps, starting with `action`."""

    state: np.ndarray
    d_r: float
    d_h: int
    action: int


def trailing_segment(episode: Episode, rng: np.random.Generator) -> Segment:
    """One training row as Algorithm 1's Train makes it: t1 uniform in {0, ..., T-1} (one rng.integers), and what
    followed. The authors' code never picks t1 = T-1, and so never learns an episode's last, often decisive, action."""
    t1 = int(rng.integers(len(episode)))
    return Segment(episode.states[t1], float(episode.rewards[t1:].sum()), len(episode) - t1, int(episode.actions[t1]))


def all_segments(episode: Episode) -> list[Segment]:
    """Every segment (t1, t2), 0 <= t1 < t2 <= T, as a row: the complete behaviour table, as the paper's Table 1 is made
    from its Figure 1's toy MDP; T (T + 1) / 2 rows, for small problems (Algorithm 1 uses the trailing ones, t2 = T)."""
    T, s, r, a = len(episode), episode.states, episode.rewards, episode.actions
    return [
        Segment(s[t1], float(r[t1:t2].sum()), t2 - t1, int(a[t1])) for t1 in range(T) for t2 in range(t1 + 1, T + 1)
    ]


def behaviour_inputs(states, d_r, d_h, scales: tuple[float, float]) -> np.ndarray:
    """f's input rows [state, d_r * return_scale, d_h * horizon_scale], one per state: the one place they are built,
    for training and acting alike. The scales bring the command to roughly the state's range (the protocol's 0.02)."""
    states = np.asarray(states, dtype=np.float64).reshape(len(d_r), -1)
    return np.column_stack([states, np.asarray(d_r) * scales[0], np.asarray(d_h) * scales[1]])


def behaviour_table(rows: list[Segment], scales: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Rows (state, d_r, d_h, action) -> the table X (behaviour_inputs), y (the actions)."""
    d_r, d_h = [r.d_r for r in rows], [r.d_h for r in rows]
    return behaviour_inputs([r.state for r in rows], d_r, d_h, scales), np.array([r.action for r in rows])


def training_table(
    episodes: list[Episode], scales: tuple[float, float], rng: np.random.Generator, segments: str = "trailing"
) -> tuple[np.ndarray, np.ndarray]:
    """Train(episodes) of Algorithm 1: a trailing segment of each episode, drawn in their order, or all (no draw)."""
    if segments == "all":
        return behaviour_table([row for e in episodes for row in all_segments(e)], scales)
    return behaviour_table([trailing_segment(e, rng) for e in episodes], scales)


def fit_table(model, X: np.ndarray, y: np.ndarray):
    """UpdateBehaviorFunction of Algorithm 1 for a learner refit anew (all but nn, as the authors'): f, fitted."""
    if len(np.unique(y)) < 2:  # possible early, with few episodes; not every classifier fits it (gradient boosting)
        return DummyClassifier(strategy="most_frequent").fit(X, y)
    return model.fit(X, y)


def minibatch_steps(model, episodes: list[Episode], steps: int, batch: int, scales, rng, classes=None):
    """UpdateBehaviorFunction for an incremental f (the network), returned: `steps` steps partial_fit(X, y, classes),
    weights kept, on `batch` episodes each (all while fewer; rng.choice, no replacement), a trailing segment each."""
    batch = min(batch, len(episodes))
    for _ in range(steps):
        picked = rng.choice(len(episodes), size=batch, replace=False)
        X, y = behaviour_table([trailing_segment(episodes[i], rng) for i in picked], scales)
        model.partial_fit(X, y, classes=classes)  # refit: every action, as scikit-learn's needs on its first call
    return model


# =========================================================================================
# 5. CollectEpisode, batched
# =========================================================================================


DEFAULT_MAX_STEPS = 1000  # the step cap of an environment registered without a time limit


def make_env(env_id: str, max_steps: int | None = None, render_mode: str | None = None) -> gym.Env:
    """gym.make with the errors a user can cause turned into one-line messages. Episodes end at the environment's time
    limit or `max_steps`; without a limit (an agent that stays alive would run forever), at DEFAULT_MAX_STEPS."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # CartPole-v0 is "out of date"
            limit = max_steps or gym.spec(env_id).max_episode_steps or DEFAULT_MAX_STEPS
            rendering = {} if render_mode is None else {"render_mode": render_mode}  # not every env takes one
            env = gym.make(env_id, max_episode_steps=limit, **rendering)
    except gym.error.DependencyNotInstalled as e:
        raise UdrlError(f"{env_id} needs Box2D, which is not installed: pip install 'gymnasium[box2d]' ({e})") from None
    except gym.error.NamespaceNotFound:
        space = env_id.split("/")[0]
        package = "ale-py" if space == "ALE" else "the package that registers them"
        raise UdrlError(f"{env_id}: no environments are registered under {space!r}: pip install {package}") from None
    except gym.error.Error as e:
        raise UdrlError(f"unknown environment {env_id!r}: give a registered Gymnasium id, e.g. CartPole-v1") from e
    if not isinstance(env.action_space, gym.spaces.Discrete):
        kind = type(env.action_space).__name__
        raise UdrlError(f"{env_id} has {kind} actions; UDRL here needs a Discrete action space (e.g. CartPole-v1)")
    if not env.observation_space.is_np_flattenable:
        kind = type(env.observation_space).__name__
        raise UdrlError(f"{env_id} has {kind} observations; accepted: Box, Discrete, and Tuple or Dict of them")
    return env


def make_envs(env_id: str, n: int, rng: np.random.Generator, max_steps: int | None = None) -> list[gym.Env]:
    """n copies of the environment, each with its own action space seeded (one rng.integers each)."""
    envs = [make_env(env_id, max_steps) for _ in range(n)]
    for env in envs:
        env.action_space.seed(int(rng.integers(2**31)))
    return envs


def encode_state(space: gym.Space, obs) -> np.ndarray:
    """An observation as a flat float vector (gymnasium.spaces.flatten), always a copy: were it a view of an array the
    environment overwrites, every stored state would be the last one, and nothing learnt, without an error."""
    return np.asarray(gym.spaces.flatten(space, obs), dtype=np.float32)  # flatten makes a new array


def greedy_actions(policy, X: np.ndarray) -> np.ndarray:
    """argmax of f's probabilities, mapped through classes_ (the actions seen in training): if action 1 never occurred,
    column 1 is action 2, and reading a column index as the action would shift every action after the missing one."""
    if not hasattr(policy, "predict_proba"):  # RidgeClassifier, LinearSVC: the argmax of their own scores
        return policy.predict(X)
    p = policy.predict_proba(X)  # before classes_: an unfitted f raises NotFittedError here
    return policy.classes_[np.argmax(p, axis=1)]


def sampled_actions(policy, X: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per row drawn from f's probabilities (one rng.random each), mapped through classes_: the authors'
    network explores so, by its own uncertainty. Inverse-CDF: the first column whose running sum passes the draw."""
    p = policy.predict_proba(X)
    u = rng.random(len(p))[:, None]
    column = np.minimum((np.cumsum(p, axis=1) < u).sum(axis=1), p.shape[1] - 1)  # the last sum may round below 1
    return policy.classes_[column]


class Stopwatch:
    """Adds up seconds per activity: `with watch("env"): ...`. Where the time of a run goes."""

    def __init__(self):
        self.seconds = collections.defaultdict(float)

    @contextlib.contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        yield
        self.seconds[name] += time.perf_counter() - start


def one_command(command: tuple[float, float], n: int) -> tuple[np.ndarray, np.ndarray]:
    """One command (d_r, d_h) for n episodes, as collect_episodes takes commands: two arrays."""
    return np.full(n, float(command[0])), np.full(n, float(command[1]))


def next_actions(policy, running: list, obs: list, commands, epsilon: float, rng, scales, sample: bool, watch) -> dict:
    """One step's actions in collect_episodes: {i: f's action} for the running episodes i that ask f, in ONE call (a
    forest's call costs milliseconds whatever the batch); the others act at random. Epsilon-greedy: one rng.random per
    running episode (policy None too), those under epsilon explore; with `sample`, all draw from f's probabilities."""
    if policy is not None and sample:
        asked = running
    else:
        explore = rng.random(len(running)) < epsilon
        asked = [i for i, explores in zip(running, explore, strict=True) if not explores] if policy is not None else []
    if not asked:
        return {}
    X = behaviour_inputs([obs[i] for i in asked], commands[0][asked], commands[1][asked], scales)
    with watch("act"):
        found = sampled_actions(policy, X, rng) if sample else greedy_actions(policy, X)
    return dict(zip(asked, found, strict=True))


def collect_episodes(
    envs, policy, commands, epsilon: float, rng: np.random.Generator, *, scales=None, sample=False, watch=None
) -> tuple[list[Episode], int]:
    """CollectEpisode(d_r, d_h) of Algorithm 1 for len(envs) episodes at once, in lockstep: each environment plays one
    episode, the i-th starting with d_r[i] and d_h[i] of `commands` (sample_commands, one_command), and f acts for all
    the running ones at once (next_actions: epsilon-greedy, or with `sample` drawn from f's probabilities). `policy` is
    anything with predict_proba and classes_ (or predict): f, or its faster equivalent (acting_policy); `policy=None`
    acts at random, by each env's action_space (make_envs seeds it), `commands` then may be None. Draws from rng: a
    reset seed per environment, then at each step next_actions'. Returns the episodes (in envs' order) and the steps."""
    if policy is not None and (scales is None or commands is None):
        raise TypeError("collect_episodes: f acts on commands, with scales=(return_scale, horizon_scale): give both")
    n, watch = len(envs), watch or Stopwatch()
    commands = np.array([np.zeros(n), np.ones(n)] if commands is None else commands, dtype=np.float64)
    if commands.shape != (2, n):  # one_command((d_r, d_h), n) gives the same command to all
        raise ValueError(f"commands must be (d_r, d_h), two arrays of {n} values (one per env), got {commands.shape}")
    d_r, d_h = commands
    obs = [encode_state(env.observation_space, env.reset(seed=int(rng.integers(2**31)))[0]) for env in envs]
    taken = [[] for _ in range(n)]  # each episode's steps: (s_t, a_t, r_t)
    running, steps = list(range(n)), 0
    while running:
        chosen = next_actions(policy, running, obs, (d_r, d_h), epsilon, rng, scales, sample, watch)
        with watch("env"):
            still_running = []
            for i in running:
                a = int(chosen[i]) if i in chosen else int(envs[i].action_space.sample())
                next_obs, r, terminated, truncated, _ = envs[i].step(a)
                taken[i].append((obs[i], a, float(r)))
                d_r[i] -= r  # as the paper updates it: the return still to collect
                d_h[i] = max(d_h[i] - 1.0, 1.0)  # never zero: a late episode still asks for "the rest in one step"
                obs[i] = encode_state(envs[i].observation_space, next_obs)
                if not (terminated or truncated):  # an episode ended is not reset: no step of a next one leaks in
                    still_running.append(i)
            steps, running = steps + len(running), still_running
    arrays = (zip(*episode, strict=True) for episode in taken)  # per episode: states, actions, rewards
    return [Episode(np.array(s, dtype=np.float32), np.array(a), np.array(r)) for s, a, r in arrays], steps


# =========================================================================================
# 6. The learner registry
# =========================================================================================


class Learner(NamedTuple):
    """A registered behaviour function."""

    make: object  # make() gives an unfitted classifier with scikit-learn's API
    about: str  # its line in --help
    incremental: bool = False  # kept, fed partial_fit(X, y, classes) (minibatch_steps), or refit anew (fit_table)
    defaults: dict | None = None  # its values for settings left at None


class Registry(dict):
    """LEARNERS: name -> Learner; a (make, about, ...) tuple stored in it is made a Learner."""

    def __setitem__(self, name: str, learner) -> None:
        if not callable((learner := Learner(*learner)).make):  # an estimator itself, as DecisionTreeClassifier()
            hint = "a class, or functools.partial(DecisionTreeClassifier, max_depth=4)"
            raise UdrlError(f"LEARNERS[{name!r}]: give what makes a fresh classifier ({hint}), not {learner.make!r}")
        super().__setitem__(name, learner)

    def update(self, *others, **learners) -> None:  # each one as LEARNERS[name] = learner
        for name, learner in dict(*others, **learners).items():
            self[name] = learner


# The paper's learners that scikit-learn has, with its defaults, as in the paper (100 trees, k = 5). The other two, the
# network (nn) and SAMME.R AdaBoost (removed from scikit-learn), are udrl's own classes; each is added where it is
# written, as your own can be (see the README): udrl.LEARNERS["tree"] = (DecisionTreeClassifier, "a single tree")
LEARNERS = Registry(rf=Learner(RandomForestClassifier, "random forest"))
LEARNERS["et"] = Learner(ExtraTreesClassifier, "extremely randomized trees (extra-trees)")
LEARNERS["gb"] = Learner(GradientBoostingClassifier, "gradient boosting, the paper's 'XGBoost' (alias: xgboost)")
LEARNERS["knn"] = Learner(KNeighborsClassifier, "k-nearest neighbours, k = 5")
ALIASES = {"xgboost": "gb"}
PAPER_LEARNERS = ["nn", "rf", "et", "adaboost", "gb", "knn"]  # what --learner all runs


def learner_names() -> list[str]:
    """The registered learners' names: the paper's six first, in the paper's order."""
    return [*(n for n in PAPER_LEARNERS if n in LEARNERS), *(n for n in LEARNERS if n not in PAPER_LEARNERS)]


def learner_name(name: str) -> str:
    """A learner's registry name, aliases resolved; UdrlError for an unknown one."""
    wanted = ALIASES.get(name.lower(), name.lower())
    if (found := next((n for n in LEARNERS if n.lower() == wanted), None)) is None:  # "MyTree" as registered
        raise UdrlError(f"unknown learner {name!r}; accepted: {', '.join(learner_names())} (xgboost = gb)")
    return found


def new_learner(name: str, n_actions: int, random_state: int):
    """A fresh, unfitted f from the registry, given `random_state` and `n_actions` if it has them (not KNN)."""
    if isinstance(model := LEARNERS[name].make(), RegressorMixin):  # its predictions are no actions
        raise UdrlError(f"learner {name!r} is a regressor ({type(model).__name__}): f picks actions: a classifier")
    wanted = {"random_state": random_state, "n_actions": n_actions}
    return model.set_params(**{key: value for key, value in wanted.items() if key in model.get_params()})


def resolved(settings: Settings) -> Settings:
    """The settings a run uses (a copy): checked, the learner's name as registered, each at None given its value: 50
    warm-up episodes and 'epsilon', or the learner's own (nn: 260 and 'sample', the authors'; the paper: epsilon)."""
    s, name = settings.check(), learner_name(settings.learner)
    learner = LEARNERS[name]
    own = {"warm_up": 50, "exploration": "epsilon", **(learner.defaults or {})}
    s = dataclasses.replace(s, learner=name, **{k: v for k, v in own.items() if getattr(s, k) is None})
    if s.exploration == "sample" and not hasattr(model := learner.make(), "predict_proba"):
        problem = f"draws actions from f's probabilities, and {type(model).__name__} has no predict_proba"
        raise UdrlError(f"--exploration sample {problem}: use --exploration epsilon")
    return s


FASTER_POLICIES = {}  # what acts for a fitted f, by its class, if not f: a faster one with the same probabilities


def acting_policy(model, acting: str = "fast"):
    """What acts for `model`: with acting='fast', FASTER_POLICIES' faster equivalent for its very class, or `model`."""
    faster = FASTER_POLICIES.get(type(model)) if acting == "fast" else None
    return model if faster is None else faster(model)


# =========================================================================================
# 7. The training loop
# =========================================================================================


@dataclass
class Agent:
    """A behaviour function and how it was made: what `train` fills in and `save_agent` keeps. One made by hand
    (evaluate, explain, distill): Agent(settings, model=f, policy=acting_policy(f), buffer=a ReplayBuffer)."""

    settings: Settings  # as given, the learner's name as registered (resolved(settings): the values used)
    model: object = None  # the fitted behaviour function (scikit-learn API), None before the first fit
    policy: object = None  # what acts: acting_policy(model, settings.acting)
    history: list = field(default_factory=list)  # one dict per iteration (see CURVE_COLUMNS)
    episode_commands: list = field(default_factory=list)  # the starting (d_r, d_h) of every exploratory episode
    seconds: dict = field(default_factory=dict)  # training's, per activity (Stopwatch)
    env_steps: int = 0
    buffer: ReplayBuffer | None = None  # the replay buffer as training left it, to inspect (agent.buffer.best(5))
    table: tuple | None = None  # the last refit's (X, y, random_state): the agent file keeps it, and f is refit from it

    def __post_init__(self):  # xgboost -> gb, RF -> rf: the name save_agent writes and load_agent looks up in LEARNERS
        self.settings = dataclasses.replace(self.settings, learner=learner_name(self.settings.learner))


CURVE_COLUMNS = ["iteration", "return_mean", "return_std", "desired_return", "desired_horizon", "env_steps", "seconds"]


def refit(model, s: Settings, episodes: list[Episode], n_actions: int, rng: np.random.Generator) -> tuple:
    """UpdateBehaviorFunction of Algorithm 1: f and its table (X, y, random_state), the random_state drawn first."""
    if LEARNERS[s.learner].incremental:
        return minibatch_steps(model, episodes, s.nn_steps, s.nn_batch, s.scales, rng, np.arange(n_actions)), None
    seed = int(rng.integers(2**31))
    table = (*training_table(episodes, s.scales, rng, s.segments), seed)
    return fit_table(new_learner(s.learner, n_actions, seed), *table[:2]), table


def train(agent: Agent, progress=None) -> Agent:
    """Algorithm 1: warm-up, then `iterations` times: refit f, sample commands, collect. Fills in agent.model, policy,
    table and history as it goes (interrupted, Ctrl-C, it holds all learnt so far); calls `progress(agent)` after each.

    Departure: the authors' code samples each command from a buffer holding the episodes before it; here an iteration's
    episodes run in lockstep, so their commands come from the buffer as the iteration starts.

    Draws from rng = default_rng(seed), in this order (a loop that draws the same gets the same curve):
    make_envs(episodes_per_iter), kept for every iteration, then make_envs(warm_up); the warm-up's collect_episodes;
    first_seed = rng.integers(2**31), drawn for every learner (results/ was made so), an incremental f's random_state;
    then per iteration: refit, sample_commands, collect_episodes."""
    s = resolved(agent.settings)
    rng, watch, start = np.random.default_rng(s.seed), Stopwatch(), time.perf_counter()
    agent.seconds = watch.seconds
    envs = make_envs(s.env, s.episodes_per_iter, rng, s.max_steps)
    agent.buffer = buffer = ReplayBuffer(s.buffer_size)
    episodes, steps = collect_episodes(make_envs(s.env, s.warm_up, rng, s.max_steps), None, None, 1.0, rng, watch=watch)
    agent.env_steps += steps
    buffer.add(*episodes)

    # Algorithm 1 starts f with random parameters; only an incremental f keeps them (see Draws)
    n_actions, first_seed = envs[0].action_space.n, int(rng.integers(2**31))
    model = new_learner(s.learner, n_actions, first_seed) if LEARNERS[s.learner].incremental else None
    shared, sample = s.commands == "iteration", s.exploration == "sample"
    # one BLAS/OpenMP thread (torch's too: imported by now) while training, several times faster on busy cores; the
    # paper's six skip scikit-learn's check of their parameters (valid; ~10% of a gb, adaboost or knn refit)
    with threadpool_limits(1), sklearn.config_context(skip_parameter_validation=s.learner in PAPER_LEARNERS):
        for iteration in range(1, s.iterations + 1):
            with watch("fit"):
                model, table = refit(model, s, buffer.episodes, n_actions, rng)
                agent.model, agent.policy, agent.table = model, acting_policy(model, s.acting), table
            d_r, d_h = sample_commands(buffer, s.last_few, len(envs), rng, shared=shared)
            episodes, steps = collect_episodes(
                envs, agent.policy, (d_r, d_h), s.epsilon, rng, scales=s.scales, sample=sample, watch=watch
            )
            agent.env_steps += steps
            buffer.add(*episodes)
            # its commands and curve row kept together, its episodes done: commands.csv and curve.csv always agree
            agent.episode_commands += list(zip(d_r.tolist(), d_h.tolist(), strict=True))
            returns = [e.total_return for e in episodes]
            desired = float(d_r[0] if shared else np.mean(d_r))  # [0]: exact; d_h: one for all
            row = (iteration, float(np.mean(returns)), float(np.std(returns)), desired, float(d_h[0]), agent.env_steps)
            agent.history.append(dict(zip(CURVE_COLUMNS, (*row, time.perf_counter() - start), strict=True)))
            if progress is not None:
                progress(agent)
    return agent


# =========================================================================================
# 8. Evaluation
# =========================================================================================


def fixed_command(env_id: str) -> bool:
    """CartPole is evaluated with (max steps, max steps), whatever the agent was asked in training."""
    return env_id.startswith("CartPole")


def cut(values: np.ndarray) -> np.ndarray:
    """Values cut toward zero to whole numbers, as the authors' script does (`astype(int)`). Edge case: |value| < 10 is
    cut to two significant digits (FrozenLake's returns, in [0, 1], would all be 0: a command the agent never saw)."""
    v = np.asarray(values, dtype=np.float64)
    step = np.minimum(1.0, 10.0 ** (np.floor(np.log10(np.maximum(np.abs(v), 1e-9))) - 1))
    return np.round(np.trunc(np.round(v / step, 6)) * step, 9)


def most_common(values: np.ndarray) -> float:
    """The mode; among equally common values, the smallest (as numpy's unique and scipy's mode)."""
    found, counts = np.unique(values, return_counts=True)
    return float(found[np.argmax(counts)])


def evaluation_command(agent: Agent) -> tuple[float, float]:
    """The fixed command (d_r, d_h) of the final evaluation (paper Table 3): eval_command if set; on CartPole, max steps
    for both; else one asked in training, by eval_rule: 'script' (the authors'), the most common d_r and, apart, d_h of
    the last 100 iterations, each `cut`; 'text', the most common command of the last 100 episodes."""
    s = agent.settings
    if s.eval_command is not None:
        return tuple(float(v) for v in s.eval_command)
    if fixed_command(s.env):
        horizon = float(s.max_steps or gym.spec(s.env).max_episode_steps)
        return horizon, horizon
    if s.eval_rule == "script":
        recent = np.array(agent.episode_commands[-100 * s.episodes_per_iter :])
        return most_common(cut(recent[:, 0])), most_common(cut(recent[:, 1]))
    recent = [(round(d_r), round(d_h)) for d_r, d_h in agent.episode_commands[-100:]]
    counts = collections.Counter(recent)
    latest = max(reversed(recent), key=counts.__getitem__)  # max keeps the first it meets: the latest on a tie
    return float(latest[0]), float(latest[1])


def greedy_episodes(agent: Agent, command, episodes: int, seed: int, epsilon: float = 0.0) -> list[Episode]:
    """Episodes with one fixed command (d_r, d_h), in lockstep, from default_rng(seed): greedy, or epsilon-greedy."""
    rng, s = np.random.default_rng(seed), agent.settings
    envs = make_envs(s.env, episodes, rng, s.max_steps)
    found, _ = collect_episodes(envs, agent.policy, one_command(command, episodes), epsilon, rng, scales=s.scales)
    for env in envs:
        env.close()
    return found


def evaluate(agent: Agent, command: tuple[float, float], episodes: int, seed: int) -> np.ndarray:
    """The returns of `episodes` greedy episodes with one fixed command (see greedy_episodes)."""
    return np.array([e.total_return for e in greedy_episodes(agent, command, episodes, seed)])


def evaluation_seed(settings: Settings) -> int:
    """The seed of a run's evaluation episodes: its own seed + 1, apart from training's."""
    return settings.seed + 1


# =========================================================================================
# 9. The network: the `nn` behaviour function
# =========================================================================================


@functools.cache  # imported once; each later call, in the acting loop too, is a lookup
def imported_torch():
    """PyTorch, imported when the network is first made or loaded: every other learner runs without it."""
    try:
        import torch
    except ImportError:
        raise UdrlError("the nn learner needs PyTorch, which is not installed: pip install torch") from None
    return torch


def checked_table(model, X, y, reset: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A training table checked as scikit-learn checks one (its 1.6 validate_data, written out for older releases): X
    numbers, 2-d, finite, dense, not empty, y a label per row, else a ValueError; `reset` records n_features_in_."""
    X, y = check_X_y(X, y)
    check_classification_targets(y)
    if reset:
        model.n_features_in_ = X.shape[1]
    return checked_inputs(model, X), y


def checked_inputs(model, X) -> np.ndarray:
    """Inputs to a fitted model, checked as its table was, with the number of features it was fitted on."""
    check_is_fitted(model, "n_features_in_")
    X = check_array(X)
    if X.shape[1] != model.n_features_in_:
        name, expected = type(model).__name__, model.n_features_in_
        raise ValueError(f"X has {X.shape[1]} features, but {name} is expecting {expected} features as input")
    return X


class TorchBehaviour(ClassifierMixin, BaseEstimator):
    """The `nn` behaviour function, a scikit-learn classifier, not refit from scratch: each `partial_fit(X, y)` takes
    ONE Adam step (lr 1e-3, cross-entropy on the logits; the authors' code softmaxes twice), the weights carried over.
    Its classes are learnt from y (or partial_fit's first `classes`) unless `n_actions` is given, as UDRL gives it:
    every action 0 .. n_actions - 1. `fit` (scikit-learn's tools) makes `max_iter` passes over X on a new network."""

    def __init__(self, n_actions=None, lr=1e-3, max_iter=100, batch_size=256, random_state=0):
        self.n_actions, self.lr, self.max_iter = n_actions, lr, max_iter
        self.batch_size, self.random_state = batch_size, random_state

    def partial_fit(self, X, y, classes=None) -> TorchBehaviour:
        """One Adam step on the minibatch (the first call makes the network); later, a plain table skips the checks."""
        first = not hasattr(self, "net_")
        if first or not self.plain_table(X, y):  # for speed: the checks take a third of a step
            X, y = checked_table(self, X, y, reset=first)
        if first:
            if classes is None:
                classes = np.arange(self.n_actions) if self.n_actions is not None else y
            self.classes_ = np.unique(classes)
            r = self.random_state  # a whole number, or one drawn from it (None: from numpy's global state)
            seed = r if isinstance(r, int | np.integer) else sklearn.utils.check_random_state(r).randint(2**31)
            torch = imported_torch()
            with torch.random.fork_rng(devices=[]):  # torch's own random numbers are left as they were
                torch.manual_seed(int(seed))
                self.make_network()
        if len(unknown := np.setdiff1d(y, self.classes_)):
            raise ValueError(f"y has labels {unknown.tolist()} that are not in classes_ {self.classes_.tolist()}")
        return self.adam_step(X, y)

    def plain_table(self, X, y) -> bool:
        """Would scikit-learn's checks pass the table X, y as it is (see partial_fit)?"""
        arrays = type(X) is np.ndarray and type(y) is np.ndarray and X.dtype == np.float64 and y.dtype.kind in "iu"
        shapes = arrays and X.ndim == 2 and X.shape[1] == self.n_features_in_ and y.shape == (len(X),) and len(X) > 0
        return shapes and bool(np.isfinite(X).all())

    def make_network(self) -> None:
        """The authors' network and its Adam: a sigmoid embedding of the state times one of the command (the last two
        inputs; Srivastava et al. 2019's multiplicative interaction), three 64-unit ReLU layers, a logit per class (two
        inputs or fewer: the state's alone); weights as torch's random numbers stand (partial_fit seeds them)."""
        torch = imported_torch()
        nn, n_command = torch.nn, 2 if self.n_features_in_ > 2 else 0
        embedding = lambda n: nn.Sequential(nn.Linear(n, 64), nn.Sigmoid())  # noqa: E731
        parts = {"state_embedding": embedding(self.n_features_in_ - n_command)}
        parts.update({"command_embedding": embedding(n_command)} if n_command else {})
        layers = [layer for _ in range(3) for layer in (nn.Linear(64, 64), nn.ReLU())]
        self.net_ = nn.ModuleDict({**parts, "head": nn.Sequential(*layers, nn.Linear(64, len(self.classes_)))})
        self.optimizer_ = torch.optim.Adam(self.net_.parameters(), lr=self.lr, foreach=True)  # faster, same numbers

    def logits(self, X: np.ndarray):
        """The network's forward pass: one logit per class for each row of X (a torch tensor)."""
        torch, net = imported_torch(), self.net_
        x = torch.as_tensor(X, dtype=torch.float32)
        if "command_embedding" not in net:
            return net.head(net.state_embedding(x))
        return net.head(net.state_embedding(x[:, :-2]) * net.command_embedding(x[:, -2:]))

    def adam_step(self, X: np.ndarray, y: np.ndarray) -> TorchBehaviour:
        """partial_fit's step, on a checked table, once partial_fit has made the network."""
        torch = imported_torch()
        self.net_.train()
        loss = torch.nn.functional.cross_entropy(self.logits(X), torch.as_tensor(np.searchsorted(self.classes_, y)))
        self.optimizer_.zero_grad()
        loss.backward()
        self.optimizer_.step()
        return self

    def fit(self, X, y) -> TorchBehaviour:
        X, y = checked_table(self, X, y, reset=True)
        for name in ("net_", "optimizer_", "classes_"):
            self.__dict__.pop(name, None)
        classes = y if self.n_actions is None else None  # all of y's labels, not only the first minibatch's
        shuffle = np.random.RandomState(self.random_state)
        for _ in range(self.max_iter):
            rows = shuffle.permutation(len(X))
            for start in range(0, len(X), self.batch_size):
                picked = rows[start : start + self.batch_size]
                self.partial_fit(X[picked], y[picked], classes=classes)  # classes: read on the first call only
        self.n_iter_ = self.max_iter
        return self

    def predict(self, X) -> np.ndarray:
        return greedy_actions(self, X)

    def predict_proba(self, X) -> np.ndarray:
        return self.probabilities(checked_inputs(self, X))

    def probabilities(self, X: np.ndarray) -> np.ndarray:
        """What acts (FASTER_POLICIES): predict_proba without its checks (a third of a step) unless X has NaN or inf."""
        if not np.isfinite(X).all():
            return self.predict_proba(X)
        torch = imported_torch()
        self.net_.eval()
        with torch.no_grad():
            return torch.softmax(self.logits(X), dim=1).numpy()


def network() -> TorchBehaviour:
    """The nn learner's factory: a TorchBehaviour, PyTorch imported (or a line saying how to install it)."""
    imported_torch()
    return TorchBehaviour()


LEARNERS["nn"] = Learner(
    network,
    "neural network (PyTorch), weights carried over between iterations",
    incremental=True,
    defaults={"warm_up": 260, "exploration": "sample"},  # the authors' code: see Settings, resolved
)
FASTER_POLICIES[TorchBehaviour] = lambda f: SimpleNamespace(classes_=f.classes_, predict_proba=f.probabilities)


# =========================================================================================
# 10. AdaBoost as the paper ran it: SAMME.R
# =========================================================================================


class SAMMERAdaBoost(ClassifierMixin, BaseEstimator):
    """AdaBoost as the paper ran it: SAMME.R (Zhu et al. 2009, Algorithm 4) on decision stumps, the default of the
    authors' scikit-learn (1.5.2); 1.6 removed it, and SAMME (`adaboost-samme`) learns far less on Acrobot-v1
    (results/README.md). This is 1.5.2's arithmetic. SAMME.R boosts on the stumps' class probabilities p(k | x), not
    votes: round m fits a stump to the weighted rows, contributing h_m(x)_k = (K - 1) (log p_k - mean_j log p_j); the
    mean of the h_m, f's score, gives probabilities by a softmax. A row's weight is then multiplied by exp(-lr (K - 1) /
    K * sum_k y_k log p_k(x)), y coding its class as 1, others as -1 / (K - 1): rows it found unlikely weigh more."""

    def __init__(self, n_estimators: int = 50, learning_rate: float = 1.0, random_state=None):
        self.n_estimators, self.learning_rate, self.random_state = n_estimators, learning_rate, random_state

    def fit(self, X, y) -> SAMMERAdaBoost:
        X, y = checked_table(self, X, y, reset=True)
        rng = sklearn.utils.check_random_state(self.random_state)
        self.classes_ = np.unique(y)
        K, eps = len(self.classes_), np.finfo(np.float64).eps
        if K == 1:  # one class (one sample, say): a single stump, which always predicts it
            self.estimators_ = [DecisionTreeClassifier(max_depth=1).fit(X, y)]
            return self
        y_coding = np.where(self.classes_ == np.asarray(y)[:, None], 1.0, -1.0 / (K - 1))
        weight, self.estimators_ = np.full(len(y), 1.0 / len(y)), []
        for m in range(self.n_estimators):
            weight = np.clip(weight, eps, None)
            stump = DecisionTreeClassifier(max_depth=1, random_state=rng.randint(np.iinfo(np.int32).max))
            self.estimators_.append(stump.fit(X, y, sample_weight=weight))
            p = stump.predict_proba(X)
            error = np.average(self.classes_[np.argmax(p, axis=1)] != y, weights=weight)
            if error <= 0 or m == self.n_estimators - 1:  # a perfect stump, or the last: done
                break
            log_p = np.log(np.clip(p, eps, None))
            boost = -self.learning_rate * ((K - 1) / K) * (y_coding * log_p).sum(axis=1)
            weight = weight * np.exp(boost * ((weight > 0) | (boost < 0)))
            if not np.isfinite(total := weight.sum()) or total <= 0:
                break
            weight /= total
        return self

    def class_scores(self, X) -> np.ndarray:
        """f's score per class (rows, K): the mean over the stumps of their h_m(x)."""
        X = checked_inputs(self, X)
        return sum(samme_r_contribution(stump.predict_proba(X)) for stump in self.estimators_) / len(self.estimators_)

    def decision_function(self, X) -> np.ndarray:
        """As scikit-learn's: the class scores; for two classes, class 1's score less class 0's (positive: class 1)."""
        score = self.class_scores(X)
        return score[:, 1] - score[:, 0] if score.shape[1] == 2 else score

    def predict_proba(self, X) -> np.ndarray:
        return samme_r_probabilities(self.class_scores(X))

    def predict(self, X) -> np.ndarray:
        return greedy_actions(self, X)


def samme_r_contribution(p: np.ndarray) -> np.ndarray:
    """A stump's h(x)_k = (K - 1) (log p_k - mean_j log p_j) from its probabilities p (rows, K), clipped as in 1.5.2."""
    log_p, K = np.log(np.clip(p, np.finfo(np.float64).eps, None)), p.shape[1]
    return (K - 1) * (log_p - (1 / K) * log_p.sum(axis=1, keepdims=True))


def samme_r_probabilities(score: np.ndarray) -> np.ndarray:
    """SAMME.R's score -> probabilities (scikit-learn 1.5.2's): softmax(score / (K - 1)); 2 classes: +- half the gap."""
    if score.shape[1] == 2:
        margin = score[:, 1] - score[:, 0]
        return scipy.special.softmax(np.column_stack([-margin, margin]) / 2, axis=1)
    return scipy.special.softmax(score / max(score.shape[1] - 1, 1), axis=1)


def samme_adaboost() -> AdaBoostClassifier:
    """scikit-learn's AdaBoost with SAMME, its default from 1.6 on (before, the default was SAMME.R: asked by name)."""
    model = AdaBoostClassifier()
    return model.set_params(algorithm="SAMME") if model.get_params().get("algorithm") == "SAMME.R" else model


LEARNERS["adaboost"] = Learner(SAMMERAdaBoost, "AdaBoost (SAMME.R) with decision stumps, as the paper ran it")
LEARNERS["adaboost-samme"] = Learner(samme_adaboost, "scikit-learn's AdaBoost (SAMME), which has replaced SAMME.R")


# =========================================================================================
# 11. Acting faster: the same probabilities, without scikit-learn's per-call overhead
# =========================================================================================


class FlatForest:
    """A fitted random forest or extra-trees as flat NumPy arrays, to act fast: scikit-learn's `predict_proba` makes a
    Python call per tree (milliseconds for 100 trees, more than the simulator's step). A tree (`tree_`) stores node i as
    a split, "go left if x[feature[i]] <= threshold[i], else right", to children_left[i] or children_right[i], or as a
    leaf (children -1) whose value[i] holds the class fractions of the training samples that ended there. The trees'
    nodes are concatenated into one array per field, shifted by where each tree starts, a leaf its own children; each
    step moves every (row, tree) pair a level down. The leaves' mean value is the forest's own probability, not merely
    close. What it saves: results/README.md ("Performance"), `pytest -m bench -s -k acting`."""

    def __init__(self, forest):
        trees = [estimator.tree_ for estimator in forest.estimators_]
        starts = np.cumsum([0] + [t.node_count for t in trees[:-1]])
        children = []
        for tree, start in zip(trees, starts, strict=True):
            node, leaf = np.arange(tree.node_count), tree.children_left == -1
            left, right = np.where(leaf, node, tree.children_left), np.where(leaf, node, tree.children_right)
            children.append(np.column_stack([left, right]) + start)
        self.children_ = np.concatenate(children).ravel()  # [left_0, right_0, left_1, ...]
        self.feature_ = np.concatenate([np.maximum(t.feature, 0) for t in trees])  # leaves: any
        self.threshold_ = np.concatenate([t.threshold for t in trees])
        self.value_ = np.concatenate([t.value[:, 0, :] for t in trees])
        self.is_leaf_ = np.concatenate([t.children_left == -1 for t in trees])
        self.roots_, self.max_depth_, self.classes_ = starts, max(t.max_depth for t in trees), forest.classes_
        self.model_ = forest  # for inputs that are not all finite: see predict_proba

    def leaves(self, X: np.ndarray) -> np.ndarray:
        """The leaf that each row of X reaches in each tree: shape (rows, trees)."""
        X = np.asarray(X, dtype=np.float32)  # trees compare in float32, as scikit-learn does
        n_rows, n_features = X.shape
        node = np.tile(self.roots_, (n_rows, 1))  # (rows, trees): where each row is in each tree
        row_start, x = (np.arange(n_rows) * n_features)[:, None], X.ravel()
        for depth in range(1, self.max_depth_ + 1):
            go_right = x.take(row_start + self.feature_.take(node)) > self.threshold_.take(node)
            node = self.children_.take(2 * node + go_right)
            if depth % 4 == 0 and self.is_leaf_.take(node).all():  # most paths end early
                break
        return node

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """f's probabilities; inputs not all finite go to the model, which decides (or refuses) them as it does."""
        return self.probabilities(self.leaves(X)) if np.isfinite(X).all() else self.model_.predict_proba(X)

    def probabilities(self, leaves: np.ndarray) -> np.ndarray:
        """The mean over the trees of the values of their leaves (rows, trees)."""
        return self.value_.take(leaves, axis=0).sum(axis=1) / len(self.roots_)


class FlatAdaBoost(FlatForest):
    """A fitted AdaBoost (SAMME), flattened: each tree votes its weight w for its leaf's class, -w / (K - 1) for the
    others; the votes over the total weight go through SAMME.R's softmax (Zhu et al. 2009, eq. 15): the same numbers."""

    def __init__(self, model: AdaBoostClassifier):
        super().__init__(model)
        self.leaf_class_ = np.argmax(self.value_, axis=1)
        self.weights_, self.total_weight_ = model.estimator_weights_[: len(self.roots_)], model.estimator_weights_.sum()

    def probabilities(self, leaves: np.ndarray) -> np.ndarray:
        K = len(self.classes_)
        votes_for = self.leaf_class_.take(leaves)[:, :, None] == np.arange(K)  # (rows, trees, K)
        votes = np.where(votes_for, self.weights_[:, None], (-1 / (K - 1) * self.weights_)[:, None])
        return samme_r_probabilities(votes.sum(axis=1) / self.total_weight_)  # SAMME's softmax is SAMME.R's


class FlatSAMMER(FlatForest):
    """A fitted SAMMERAdaBoost, flattened: a leaf holds its contribution h_k (computed once); their mean: f's score."""

    def __init__(self, model: SAMMERAdaBoost):
        super().__init__(model)
        self.value_ = samme_r_contribution(self.value_)

    def probabilities(self, leaves: np.ndarray) -> np.ndarray:
        return samme_r_probabilities(super().probabilities(leaves))  # the mean of the h_m: SAMMERAdaBoost.class_scores


def flat_adaboost(model: AdaBoostClassifier):
    """FlatAdaBoost for SAMME on trees, 2 classes or more; else the model (one class, SAMME.R before 1.6, no trees)."""
    trees = all(isinstance(e, DecisionTreeClassifier) for e in model.estimators_)
    if trees and len(model.classes_) > 1 and model.get_params().get("algorithm") != "SAMME.R":
        return FlatAdaBoost(model)
    return model


# The ensembles whose estimators_ are decision trees (ensemble_trees reads them), each flattened to act. Measured:
# gradient boosting and knn cost well under a millisecond a call; they act as they are.
TREE_ENSEMBLES = {RandomForestClassifier: FlatForest, ExtraTreesClassifier: FlatForest}
TREE_ENSEMBLES.update({AdaBoostClassifier: flat_adaboost, SAMMERAdaBoost: FlatSAMMER})
FASTER_POLICIES.update(TREE_ENSEMBLES)


# =========================================================================================
# 12. Why did it act, and does it obey?
# =========================================================================================


def csv_text(header: list[str], rows) -> str:
    """A CSV file's text: the header, then the rows."""
    text = io.StringIO()
    csv.writer(text).writerows([header, *rows])
    return text.getvalue()


def read_json(path: Path):
    """A JSON file that udrl wrote (UTF-8, whatever the locale: cp1252 on a Windows laptop)."""
    return json.loads(path.read_text(encoding="utf-8"))


def write_atomically(path: Path, data: str | bytes) -> None:
    """One file through write_files, as every file udrl writes: a reader (or a resumed grid) never sees half of it."""
    write_files({path: data})


def write_files(files: dict) -> None:
    """Write each file (path -> text or bytes) under a fresh temporary name beside it, flushed to the disk, then rename
    them in order: no reader sees half a file, two writers never collide. A crash between renames can leave some files
    new, so the last (a run's result.json) marks the set done; an error writing (a full disk: one line) changes none."""
    temporaries = {}
    try:
        for path, data in files.items():
            temporaries[path] = path.with_name(f"{path.name}.{secrets.token_hex(6)}.tmp")
            with temporaries[path].open("xb") as f:  # "x": created here, or an error (a link there too)
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
                f.flush()
                os.fsync(f.fileno())
    except BaseException as e:  # an error writing, or encoding a name: no temporary is left
        for temporary in temporaries.values():
            temporary.unlink(missing_ok=True)
        if getattr(e, "errno", None) in (errno.ENOSPC, errno.EDQUOT):
            raise UdrlError(f"the disk is full: {path} could not be written ({e.strerror}); free some space") from None
        raise
    for path, temporary in temporaries.items():
        os.replace(temporary, path)


NAMES = {  # each environment's observation (the paper's symbols) and actions (Gymnasium's), "|" apart
    "CartPole": ("x|x_dot|theta|theta_dot", "push left|push right"),
    "Acrobot": ("cos_theta1|sin_theta1|cos_theta2|sin_theta2|theta1_dot|theta2_dot", "torque -1|torque 0|torque +1"),
    "LunarLander": (
        "x|y|vx|vy|angle|angular_velocity|left_contact|right_contact",
        "do nothing|fire left engine|fire main engine|fire right engine",
    ),
}


def feature_names(env_id: str, n_state: int) -> list[str]:
    """The names of f's inputs: the state's n_state (s0, s1, ... for an unknown env), then d_r, d_h."""
    names = NAMES.get(env_id.split("-")[0], ("", ""))[0].split("|")
    return [*(names if len(names) == n_state else [f"s{k}" for k in range(n_state)]), "d_r", "d_h"]


def action_names(env_id: str, n_actions: int) -> list[str]:
    """The names of an environment's n_actions actions ('action 0', 'action 1', ... for an unknown env)."""
    names = NAMES.get(env_id.split("-")[0], ("", ""))[1].split("|")
    return names if len(names) == n_actions else [f"action {k}" for k in range(n_actions)]


def episode_inputs(episode: Episode, command: tuple[float, float], scales: tuple[float, float]) -> np.ndarray:
    """The inputs f was given at each step of an episode played with `command` (updated as in collect_episodes)."""
    collected = np.concatenate([[0.0], np.cumsum(episode.rewards)[:-1]])
    d_h = np.maximum(command[1] - np.arange(len(episode)), 1.0)
    return behaviour_inputs(episode.states, command[0] - collected, d_h, scales)


def ensemble_trees(model) -> list:
    """The decision trees inside a fitted tree ensemble, in order."""
    if isinstance(model, tuple(TREE_ENSEMBLES)):
        return list(model.estimators_)
    if isinstance(model, GradientBoostingClassifier):
        return list(model.estimators_.ravel())  # n_stages x (1 or n_classes) regression trees
    if isinstance(model, DecisionTreeClassifier):
        return [model]  # a single tree: the most interpretable behaviour function of all
    problem = f"per-state importance needs trees (rf, et, gb, adaboost, a decision tree), not {type(model).__name__}"
    raise UdrlError(f"{problem}; permutation importance works for every learner")


def path_drops(tree, X: np.ndarray) -> np.ndarray:
    """Per row of X, the impurity drops along its decision path in one tree, (rows, features): each split n on the path
    credits its feature with impurity(n) - impurity(c), c the child the row enters; as a product of decision_path(X),
    "row visits node", and `credit`: at each non-root node, the drop from its parent, in the parent's feature."""
    t = tree.tree_
    splits = np.flatnonzero(t.children_left != -1)
    parent = np.full(t.node_count, -1)
    parent[t.children_left[splits]] = parent[t.children_right[splits]] = splits
    child = np.flatnonzero(parent >= 0)
    drop = t.impurity[parent[child]] - t.impurity[child]
    credit = scipy.sparse.csr_matrix((drop, (child, t.feature[parent[child]])), shape=(t.node_count, t.n_features))
    return (tree.decision_path(np.asarray(X, dtype=np.float32)) @ credit).toarray()


def path_importance(model, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-state feature importance of a tree ensemble (which inputs f used for each row of X): the mean and standard
    deviation over its trees (ensemble_trees) of the row's path_drops, each (rows, features). Averaged over a tree's
    training samples, weighted as it saw them, they are its mean decrease in impurity (feature_importances_
    unnormalised): MDI "for one state"; negative where a child is less pure than its parent. The paper (Figures 4-6)
    sums them over trees: the same ranking. Impurity: gradient boosting's MSE of the gradients, AdaBoost's Gini."""
    drops = np.stack([path_drops(tree, X) for tree in ensemble_trees(model)])
    return drops.mean(axis=0), drops.std(axis=0)


def returns_to_go(episode: Episode) -> np.ndarray:
    """At each step t of an episode, the return still to collect: r_t + ... + r_(T-1)."""
    return np.cumsum(episode.rewards[::-1])[::-1]


def permutation_importances(agent: Agent, episodes: int = 20, repeats: int = 10, seed: int = 0):
    """Model-agnostic importance for any learner (scikit-learn's permutation_importance): how much f's accuracy drops
    when one input is shuffled, on a table it was not trained on: every trailing segment (state, return-to-go,
    steps-to-go; action) of new epsilon-greedy episodes with the evaluation command. Returns (mean, std) per input."""
    found = greedy_episodes(agent, evaluation_command(agent), episodes, seed, epsilon=agent.settings.epsilon)
    rows = [Segment(e.states[t], g, len(e) - t, e.actions[t]) for e in found for t, g in enumerate(returns_to_go(e))]
    X, y = behaviour_table(rows, agent.settings.scales)
    found = permutation_importance(agent.model, X, y, scoring="accuracy", n_repeats=repeats, random_state=seed)
    return found.importances_mean, found.importances_std


def command_sweep(agent: Agent, returns, horizon, episodes: int = 20, seed: int = 0) -> list[dict]:
    """Does the agent obey its command? Greedy episodes for each desired return in `returns` (with `horizon`, one value
    or one per return), and what they achieved: UDRL's central promise is that asking for less gets less."""
    horizons, rows = np.broadcast_to(np.asarray(horizon, dtype=float), (len(returns),)), []
    for d_r, d_h in zip(returns, horizons, strict=True):
        achieved = evaluate(agent, (float(d_r), float(d_h)), episodes, seed)
        rows.append(dict(desired_return=float(d_r), desired_horizon=float(d_h), achieved_mean=float(achieved.mean())))
        rows[-1]["achieved_std"] = float(achieved.std())
    return rows


def obedience_commands(agent: Agent, n: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """The commands obedience is measured with, in the range f learnt from: n desired returns evenly from the 5th to the
    95th percentile of the buffer's returns to go, each with the median steps left of the nearest 5% by return to go."""
    to_go = [returns_to_go(e) for e in agent.buffer.episodes]
    R, H = np.concatenate(to_go), np.concatenate([np.arange(len(r), 0, -1) for r in to_go]).astype(float)
    returns = np.linspace(*np.percentile(R, [5, 95]), n)
    nearest = max(1, len(R) // 20)
    horizons = np.array([np.median(H[np.argsort(np.abs(R - r), kind="stable")[:nearest]]) for r in returns])
    return returns, horizons


def obedience_error(agent: Agent, commands, episodes: int = 20, seed: int = 0) -> float:
    """The mean over `commands` (desired returns, horizons) of |achieved mean - desired return| (command_sweep)."""
    swept = command_sweep(agent, *commands, episodes=episodes, seed=seed)
    return float(np.mean([abs(row["achieved_mean"] - row["desired_return"]) for row in swept]))


def explain(agent: Agent, out: Path) -> str:
    """--explain: each step of a greedy evaluation episode, its state, action and inputs' per-state importance, to
    out/importance.csv (trees), inputs' permutation importance to out/permutation.csv (out exists). Returns rankings."""
    s, command = agent.settings, evaluation_command(agent)
    (episode,) = greedy_episodes(agent, command, 1, evaluation_seed(s) + 1)  # episodes apart from the evaluation's
    X = episode_inputs(episode, command, s.scales)
    names, lines = feature_names(s.env, X.shape[1] - 2), []
    try:
        mean, std = path_importance(agent.model, X)
    except UdrlError as e:
        lines.append(f"no per-state importance: {e}")
    else:
        header = ["step", *names, "action"] + [f"{n}_{stat}" for n in names for stat in ("mean", "std")]
        unscaled = X / np.array([1.0] * (len(names) - 2) + [s.return_scale, s.horizon_scale])
        stats = [[round(v, 6) for v in row] for row in np.stack([mean, std], axis=2).reshape(len(X), -1).tolist()]
        table = ([t, *np.round(unscaled[t], 6), int(episode.actions[t]), *stats[t]] for t in range(len(X)))
        write_atomically(out / "importance.csv", csv_text(header, table))
        where = f"(return {episode.total_return:g}; {out}/importance.csv)"
        lines.append(f"inputs by per-state importance, averaged over the {len(X)} steps of one greedy episode {where}:")
        ranked = enumerate(np.argsort(-mean.mean(axis=0)), 1)
        lines += [f"  {rank:2d}. {names[i]:18s} {mean[:, i].mean():+.4f}" for rank, i in ranked]
    p_mean, p_std = permutation_importances(agent, seed=evaluation_seed(s) + 2)
    rows = ([n, round(float(m), 6), round(float(d), 6)] for n, m, d in zip(names, p_mean, p_std, strict=True))
    write_atomically(out / "permutation.csv", csv_text(["input", "accuracy_drop_mean", "accuracy_drop_std"], rows))
    lines.append(f"inputs by permutation importance (accuracy drop on a held-out UDRL table; {out}/permutation.csv):")
    ranked = enumerate(np.argsort(-p_mean), 1)
    lines += [f"  {rank:2d}. {names[i]:18s} {p_mean[i]:+.4f} +- {p_std[i]:.4f}" for rank, i in ranked]
    return "\n".join(lines)


# =========================================================================================
# 13. The policy in a few rules: one small decision tree
# =========================================================================================

UNSCALED = (1.0, 1.0)  # the command scales of the rules' inputs: d_r in reward, d_h in steps


def rules_agent(tree, agent: Agent) -> Agent:
    """The agent acting by `tree`, which reads unscaled inputs: the agent's settings with both command scales 1."""
    settings = dataclasses.replace(agent.settings, return_scale=UNSCALED[0], horizon_scale=UNSCALED[1])
    return dataclasses.replace(agent, settings=settings, model=tree, policy=tree)


def teacher_actions(agent: Agent, X: np.ndarray) -> np.ndarray:
    """The agent's greedy actions for unscaled inputs X = [state, d_r, d_h] (scaled for it here)."""
    return greedy_actions(agent.policy, behaviour_inputs(X[:, :-2], X[:, -2], X[:, -1], agent.settings.scales))


def distill(agent: Agent, depth: int = 3, rounds: int = 8, episodes_per_round: int = 20, seed: int = 0):
    """The agent's policy as one decision tree of at most `depth` levels (VIPER's DAgger), whatever its learner. Round
    0: the agent plays `episodes_per_round` greedy episodes; then each round fits a tree on every state seen so far,
    labelled with the agent's greedy action there, and the tree plays as many episodes, whose states the agent labels:
    DAgger (Ross et al. 2011) teaches the student in the states it reaches, not only in the teacher's. Half the episodes
    use the evaluation command, half the (d_r, d_h) of a trailing segment of a random buffered episode (all the
    evaluation one without a buffer): the command is part of what the tree learns.

    Returned: the round's tree whose own evaluation-command episodes scored best, as VIPER chooses (Bastani et al.
    2018), the later on a tie (it learnt from more), on episodes seeded by `seed`, not those it is measured on. The
    trees are unweighted (VIPER weights states by Q-values; UDRL has none) and read unscaled inputs: thresholds in the
    environment's units, the command in reward and steps."""
    rng, s, n = np.random.default_rng(seed), agent.settings, episodes_per_round
    envs = make_envs(s.env, n, rng, s.max_steps)
    n_eval = math.ceil(n / 2) if agent.buffer is not None and len(agent.buffer) else n  # with the evaluation command

    def play(policy, scales):
        commands = np.tile(evaluation_command(agent), (n, 1))
        for k in range(n_eval, n):  # one rng.integers, then trailing_segment's draw
            segment = trailing_segment(agent.buffer.episodes[rng.integers(len(agent.buffer))], rng)
            commands[k] = segment.d_r, segment.d_h
        found, _ = collect_episodes(envs, policy, (commands[:, 0], commands[:, 1]), 0.0, rng, scales=scales)
        X = np.concatenate([episode_inputs(e, c, UNSCALED) for e, c in zip(found, commands, strict=True)])
        return X, float(np.mean([e.total_return for e in found[:n_eval]]))

    X, _ = play(agent.policy, s.scales)
    inputs, labels, best, best_return = [X], [teacher_actions(agent, X)], None, -np.inf
    for _ in range(rounds):
        tree = DecisionTreeClassifier(max_depth=depth, random_state=seed)
        tree.fit(np.concatenate(inputs), np.concatenate(labels))
        X, own_return = play(tree, UNSCALED)
        inputs.append(X)
        labels.append(teacher_actions(agent, X))
        if own_return >= best_return:
            best, best_return = tree, own_return
    for env in envs:
        env.close()
    return best


def merged_rules(tree) -> tuple:
    """A fitted decision tree as nested rules: ("leaf", action, as predict) or ("split", feature, threshold, below,
    above), below: x[feature] <= threshold. A split whose sides end in one action is that leaf (same decisions)."""
    t = tree.tree_

    def node(i):
        if t.children_left[i] == -1:
            return ("leaf", tree.classes_[np.argmax(t.value[i, 0])].item())
        below, above = node(t.children_left[i]), node(t.children_right[i])
        if below[0] == above[0] == "leaf" and below[1] == above[1]:
            return below
        return ("split", int(t.feature[i]), float(t.threshold[i]), below, above)

    return node(0)


def rule_paths(rules: tuple) -> list[tuple[list[tuple], int]]:
    """Each rule of `rules` (merged_rules), in reading order (below before above): the conditions on its path, each
    (feature, below, threshold) as `condition` takes them, and its action; as many as there are rules after merging."""
    if rules[0] == "leaf":
        return [([], rules[1])]
    _, feature, threshold, below, above = rules
    sides = ((True, below), (False, above))
    return [([(feature, side, threshold), *path], a) for side, rule in sides for path, a in rule_paths(rule)]


def condition(names: list[str], feature: int, below: bool, threshold: float) -> str:
    """One split's side as a person reads it: "theta <= 0.02" (below) or "theta > 0.02"."""
    return f"{names[feature]} {'<=' if below else '>'} {threshold:.4g}"


def rule_in_force(rules: tuple, x: np.ndarray) -> tuple[list[tuple], int]:
    """The (conditions, action) of rule_paths(rules) deciding for one unscaled x (compared in float32, as the tree)."""
    x = np.asarray(x, dtype=np.float32).astype(np.float64)
    return next((path, a) for path, a in rule_paths(rules) if all((x[f] <= t) == below for f, below, t in path))


def rules_text(rules: tuple, names: list[str], actions: list[str]) -> str:
    """Rules as a person reads them, one condition per line, indented under the one it refines:

    theta_dot <= -0.3: push left
    theta_dot > -0.3:
        theta <= 0.02: push left
        theta > 0.02: push right
    """
    lines, said = [], []  # said: the conditions of the rule before, whose lines are written
    for path, action in rule_paths(rules):
        new = next((k for k, (c, d) in enumerate(zip(path, said, strict=False)) if c != d), len(said))
        lines += [f"{'    ' * k}{condition(names, *path[k])}:" for k in range(new, len(path))]
        lines[-1:] = [f"{lines[-1]} {actions[action]}"] if path else [actions[action]]
        said = path
    return "\n".join(lines)


def command_entries(rules: tuple, names: list[str]) -> list[str]:
    """Where the command enters the rules: each split on d_r or d_h, e.g. "d_r <= 4.5 (where theta_dot > -0.048)"."""
    found = {}  # each split once, in reading order
    for path, _ in rule_paths(rules):
        for k, (feature, _, threshold) in enumerate(path):
            if feature >= len(names) - 2:
                where = ", ".join(condition(names, *c) for c in path[:k])
                found[condition(names, feature, True, threshold) + (f" (where {where})" if where else "")] = None
    return list(found)


def watch_it_decide(agent: Agent, tree, path: Path, seed: int = 0, every: int = 5) -> list[str]:
    """A GIF of the episode greedy_episodes(agent, its evaluation command, 1, seed) plays: every
    `every`-th frame, under it the command as it stands (d_r counting down, d_h), the rule of
    `tree` (distill) that decides there, and the agent's action where it differs; above it, how
    the episode ends (at the time limit, or earlier and at which step). Sized for a slide: the
    frames at the environment's own 600 px, text at 12 pt (17 px). Returns the captions."""
    import textwrap

    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.figure import Figure  # no pyplot: nothing shown, no backend switched

    class EveryFrame(gym.Wrapper):  # renders the state at reset and after every `every`-th step, and only those
        def reset(self, **kwargs):
            found, self.t, self.frames = self.env.reset(**kwargs), 0, []
            self.frames.append(self.env.render())
            return found

        def step(self, action):
            found, self.t = self.env.step(action), self.t + 1
            if self.t % every == 0:
                self.frames.append(self.env.render())
            return found

    s, command = agent.settings, evaluation_command(agent)
    env = EveryFrame(make_env(s.env, s.max_steps, render_mode="rgb_array"))
    limit = env.spec.max_episode_steps
    rng = np.random.default_rng(seed)
    env.action_space.seed(int(rng.integers(2**31)))  # as make_envs seeds it
    (episode,), _ = collect_episodes([env], agent.policy, one_command(command, 1), 0.0, rng, scales=s.scales)
    frames, X, rules = np.array(env.frames), episode_inputs(episode, command, UNSCALED), merged_rules(tree)
    drawn = np.flatnonzero((frames != frames[0, 0, 0]).any(axis=(0, 2, 3)))  # the rows not all background
    frames = frames[:, max(drawn[0] - 40, 0) : drawn[-1] + 40] if len(drawn) else frames
    names, actions = feature_names(s.env, X.shape[1] - 2), action_names(s.env, env.action_space.n)
    env.close()
    captions = []
    for t in range(0, len(episode), every):
        conditions, action = rule_in_force(rules, X[t])
        tightest = {(f, below): (f, below, threshold) for f, below, threshold in conditions}.values()  # the deeper
        rule = " and ".join(condition(names, *c) for c in tightest) or "always"
        differs = "" if action == episode.actions[t] else f" (the agent: {actions[episode.actions[t]]})"
        captions.append(f"step {t + 1} of {len(episode)}: d_r = {X[t, -2]:.0f}, d_h = {X[t, -1]:.0f}\n")
        captions[-1] += textwrap.fill(f"{rule}: {actions[action]}{differs}", 54)
    ends = "the time limit" if len(episode) == limit else f"ended before the time limit, {limit}"
    title = f"{s.env}, {s.learner} seed {s.seed}, command ({command[0]:g}, {command[1]:g})\n"
    title += f"{len(episode)} steps, return {episode.total_return:g}: {ends}"
    dpi, width = 100, frames.shape[2] / 100  # one pixel of the frame to one of the GIF; text 12 pt = 17 px
    lines = 0.21 * max(caption.count("\n") + 1 for caption in captions)  # inches per line of 12-pt text
    top, bottom = 0.5, lines + 0.15  # the title's two lines above the frame, the caption's below
    height = frames.shape[1] / dpi + top + bottom
    fig = Figure(figsize=(width, height), dpi=dpi)
    ax = fig.add_axes((0.0, bottom / height, 1.0, (height - top - bottom) / height), frameon=False)
    ax.set(xticks=[], yticks=[])
    fig.text(0.5, 1 - 0.06 / height, title, ha="center", va="top", fontsize=12)
    image = ax.imshow(frames[0], interpolation="nearest")
    text = fig.text(0.02, (bottom - 0.08) / height, "", va="top", fontsize=12, family="monospace")
    draw = lambda k: (image.set_data(frames[k]), text.set_text(captions[k]))  # noqa: E731
    with tempfile.TemporaryDirectory() as folder:  # matplotlib's writer takes a name: then write_files, as for all
        FuncAnimation(fig, draw, frames=len(captions)).save(Path(folder, "watch.gif"), writer=PillowWriter(fps=8))
        write_files({Path(path): Path(folder, "watch.gif").read_bytes()})
    return captions


RULES_COLUMNS = "depth leaves return_mean return_std agent_return_mean agreement_on_rules_states".split()
RULES_COLUMNS += "agreement_on_agent_states obedience_error agent_obedience_error".split()
RULES_TOLERANCE = 0.05  # rules "keep" the agent's return and obedience within 5% of its return


def rules_table(agent: Agent, depths, episodes: int | None = None, seed: int = 0, **distilling) -> tuple[list, list]:
    """Distil the agent at each depth and measure the rules, played greedily with the agent's evaluation command and
    seeds (`episodes` of them, default eval_episodes): their return, agreement with the agent (on their states and on
    its) and obedience error, beside the agent's (obedience_error). Returns rows (RULES_COLUMNS) and trees, by depth."""
    s, command, n = agent.settings, evaluation_command(agent), episodes or agent.settings.eval_episodes
    agents_own = greedy_episodes(agent, command, n, evaluation_seed(s))
    on_agents = np.concatenate([episode_inputs(e, command, UNSCALED) for e in agents_own])
    agent_mean = float(np.mean([e.total_return for e in agents_own]))
    commands = obedience_commands(agent) if agent.buffer is not None and len(agent.buffer) else None
    sweep = min(20, n)  # episodes per obedience command: 20, or fewer if the evaluation has fewer
    agent_error = obedience_error(agent, commands, sweep, seed) if commands else math.nan
    rows, trees = [], []
    for depth in depths:
        tree = distill(agent, depth, seed=seed, **distilling)
        rules = rules_agent(tree, agent)
        own = greedy_episodes(rules, command, n, evaluation_seed(s))
        returns = np.array([e.total_return for e in own])
        on_rules = np.concatenate([episode_inputs(e, command, UNSCALED) for e in own])
        error = round(obedience_error(rules, commands, sweep, seed), 2) if commands else math.nan
        agreement = [np.mean(greedy_actions(tree, X) == teacher_actions(agent, X)) for X in (on_rules, on_agents)]
        measured = (returns.mean(), returns.std(), agent_mean, *agreement, error, agent_error)
        values = [depth, int(tree.get_n_leaves()), *map(round, map(float, measured), (2, 2, 2, 4, 4, 2, 2))]
        rows.append(dict(zip(RULES_COLUMNS, values, strict=True)))
        trees.append(tree)
    return rows, trees


def keeps_return(row: dict) -> bool:
    """Do the rules come within RULES_TOLERANCE (5%) of the agent's evaluation, or above it?"""
    return row["return_mean"] >= row["agent_return_mean"] - RULES_TOLERANCE * abs(row["agent_return_mean"])


def keeps_command(row: dict) -> bool:
    """Is the rules' obedience error at most the agent's plus RULES_TOLERANCE of its return? (Unmeasured, NaN: True.)"""
    allowed = row["agent_obedience_error"] + RULES_TOLERANCE * abs(row["agent_return_mean"])
    return math.isnan(row["agent_obedience_error"]) or row["obedience_error"] <= allowed


def chosen_index(rows: list[dict]) -> int:
    """The index in `rows` (rules_table's) of the smallest depth whose rules keep the agent's return and its obedience
    (keeps_return, keeps_command); if none, of those that keep the return, the one that obeys best; else the largest."""
    by_depth = [int(k) for k in np.argsort([r["depth"] for r in rows])]
    returning = [k for k in by_depth if keeps_return(rows[k])]
    if obeying := [k for k in returning if keeps_command(rows[k])]:
        return obeying[0]
    return min(returning, key=lambda k: rows[k]["obedience_error"]) if returning else by_depth[-1]


def rules_summary(agent: Agent, tree, row: dict) -> str:
    """One tree's rules under a line that says what they are and how well they do."""
    s, rules = agent.settings, merged_rules(tree)
    head = f"{s.env} / {s.learner} / seed {s.seed} as a tree of depth {row['depth']} ({row['leaves']} leaves, "
    head += f"{len(rule_paths(rules))} after merging): return {row['return_mean']:.2f} +- {row['return_std']:.2f} "
    on_own, on_agents = 100 * row["agreement_on_rules_states"], 100 * row["agreement_on_agent_states"]  # percent
    head += f"(the agent: {row['agent_return_mean']:.2f}); takes the agent's action in {on_own:.1f}% of its own states "
    head += f"and {on_agents:.1f}% of the agent's"
    if not math.isnan(row["agent_obedience_error"]):
        head += f"; asked for other returns, misses by {row['obedience_error']:.1f} on average "
        head += f"(the agent: {row['agent_obedience_error']:.1f})"
    if row["return_mean"] > row["agent_return_mean"]:
        head += "\nthe rules return more than their agent: a leaf acts the same way on every state in it, and "
        head += f"the agent's slips are where the two disagree ({100 - on_agents:.1f}% of its states)"
    if not (keeps_return(row) and keeps_command(row)):
        head += f"\nno depth keeps both the agent's return and its obedience (within {RULES_TOLERANCE:.0%}): "
        head += "these rules come nearest"
    names = feature_names(s.env, tree.n_features_in_ - 2)
    with contextlib.closing(make_env(s.env, s.max_steps)) as env:
        actions = action_names(s.env, env.action_space.n)
    enters = "; ".join(command_entries(rules, names)) or "nowhere (these rules do not read d_r or d_h)"
    return f"{head}\n{rules_text(rules, names, actions)}\nthe command enters through: {enters}"


def distill_and_report(agent: Agent, depths, out: Path | None, quiet: bool) -> tuple[list[dict], object]:
    """--rules: distil at each depth; print the rules of the smallest depth that keeps the agent's return and its
    obedience (chosen_index), then one line per depth; with `out`, out/rules.txt and .csv. Returns rows, chosen tree."""
    rows, trees = rules_table(agent, depths)
    k = chosen_index(rows)
    text = rules_summary(agent, trees[k], rows[k])
    line = "depth {depth}: {leaves:3d} leaves | return {return_mean:8.2f} +- {return_std:7.2f} "
    line += "(agent {agent_return_mean:.2f}) | agreement {agreement_on_rules_states:.3f} on its states, "
    line += "{agreement_on_agent_states:.3f} on the agent's | obedience error {obedience_error:.1f} "
    line += "(agent {agent_obedience_error:.1f})"
    if out is not None:
        write_atomically(out / "rules.txt", text + "\n")
        write_atomically(out / "rules.csv", csv_text(RULES_COLUMNS, ([r[c] for c in RULES_COLUMNS] for r in rows)))
    if not quiet:
        print(text + "\n\n" + "\n".join(line.format(**r) for r in rows))
    return rows, trees[k]


# =========================================================================================
# 14. Where does it fail: the start map
# =========================================================================================

START_STATES = {  # set through unwrapped.state: its inputs, reset's box (+- each), the two inputs mapped, a good end
    "CartPole": (("x", "x_dot", "theta", "theta_dot"), 0.05, (2, 3), "limit"),
    "Acrobot": (("theta1", "theta2", "theta1_dot", "theta2_dot"), 0.1, (0, 1), "line"),
}
MAP_POINTS = 5  # --map's grid: this many values of each input, 5 ** 4 = 625 starts a box


def start_state(env_id: str) -> tuple:
    """START_STATES' entry for env_id, or UdrlError: no other environment's start state can be set so."""
    if env_id.split("-")[0] not in START_STATES:
        raise UdrlError(f"--map: {env_id}'s start state cannot be set (CartPole's and Acrobot's can: unwrapped.state)")
    return START_STATES[env_id.split("-")[0]]


class StartAt(gym.Wrapper):
    """The environment, put by each reset into the start state `start` (its unwrapped.state), observed as documented (no
    public call recomputes an observation: reset's options bound all inputs alike; Acrobot's _get_ob is private)."""

    def __init__(self, env: gym.Env, start: np.ndarray):
        super().__init__(env)
        self.start, self.ended, self.cartpole = start, None, start_state(env.spec.id)[3] == "limit"

    def reset(self, **kwargs):
        info, env = self.env.reset(**kwargs)[1], self.unwrapped
        s = env.state = np.asarray(self.start, dtype=env.state.dtype)
        angles = [f(angle) for angle in s[:2] for f in (np.cos, np.sin)]  # Acrobot's: cos and sin of each angle
        return np.array(s if self.cartpole else [*angles, *s[2:]], dtype=np.float32), info  # CartPole's: the state

    def step(self, action):
        found, env = self.env.step(action), self.unwrapped
        if found[2] and self.cartpole:  # it fails at one of its two limits
            self.ended = "cart position" if abs(env.state[0]) > env.x_threshold else "pole angle"
        elif found[2] or found[3]:
            self.ended = "line" if found[2] else "limit"
        return found


def start_map(agent: Agent, box, points: int) -> tuple[np.ndarray, list[Episode], list[str]]:
    """Where does the policy fail? The agent (or a rules_agent) played greedily with its evaluation command from each
    start of a grid over `box` (low, high), `points` values per input, in lockstep; a start replaces the state that the
    reset seed drawn from default_rng(0) gave. Returns the starts (rows), their episodes and what ended each."""
    s, axes = agent.settings, [np.linspace(low, high, points) for low, high in zip(*box, strict=True)]
    start_state(s.env)
    starts, rng = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes)), np.random.default_rng(0)
    envs = [StartAt(env, x) for env, x in zip(make_envs(s.env, len(starts), rng, s.max_steps), starts, strict=True)]
    command = one_command(evaluation_command(agent), len(envs))
    found, _ = collect_episodes(envs, agent.policy, command, 0.0, rng, scales=s.scales)
    for env in envs:
        env.close()
    return starts, found, [env.ended for env in envs]


def map_figure(env_id: str, maps: dict, limit: int):
    """map.png: a panel per box (rows) and policy (columns) of `maps` ((box, policy) -> start_map's, box by box), over
    the two inputs START_STATES maps; a cell's colour: its worst episode's length (the lowest return over the other two
    inputs), its number: how many of its starts fail. For a slide of 1280 x 720 px: 640 x 360 a panel, text >= 12 pt."""
    import matplotlib.figure  # a bare Figure: no pyplot
    import matplotlib.patheffects

    names, _, (i, j), success = start_state(env_id)
    n_boxes, n_policies = (len(set(keys)) for keys in zip(*maps, strict=True))
    others = " and ".join(name for k, name in enumerate(names) if k not in (i, j))
    outline = [matplotlib.patheffects.withStroke(linewidth=3, foreground="black")]  # white digits on any colour
    with matplotlib.rc_context({"font.size": 13, "axes.titlesize": 13}):
        fig = matplotlib.figure.Figure(figsize=(6.4 * n_policies, 3.6 * n_boxes), dpi=100, layout="constrained")
        axes = fig.subplots(n_boxes, n_policies, squeeze=False)
        for ax, ((box, policy), (starts, episodes, ended)) in zip(axes.flat, maps.items(), strict=True):
            xs, ys, returns = np.unique(starts[:, i]), np.unique(starts[:, j]), [e.total_return for e in episodes]
            cells = np.array([[np.flatnonzero((starts[:, i] == x) & (starts[:, j] == y)) for x in xs] for y in ys])
            worst = np.array([[min(cell, key=returns.__getitem__) for cell in row] for row in cells])  # rows: y
            image = ax.pcolormesh(xs, ys, np.array([len(e) for e in episodes])[worst], vmin=0, vmax=limit)
            for (y, x), n in np.ndenumerate((np.array(ended) != success)[cells].sum(axis=2)):
                ax.text(xs[x], ys[y], n or "", ha="center", va="center", color="white", path_effects=outline)
            title = f"{policy}, {box}: {ended.count(success)} of {len(ended)} reach the {success}"
            ax.set(xlabel=names[i], ylabel=names[j], title=title)
        label = f"{env_id}: steps of each cell's worst start\nover {others}; its number: of its starts, those failed"
        fig.colorbar(image, ax=axes, label=label)
        fig.draw_without_rendering()  # every text made now, at these sizes
    return fig


def map_and_report(agent: Agent, tree, out: Path | None, quiet: bool) -> list[str]:
    """--map: the agent, and `tree`'s rules if given, mapped over the reset box and one 4x wider (start_map): a line per
    box and policy, printed unless `quiet`; with `out`, out/map.csv (a row per start and policy) and map.png."""
    s, started, maps, lines, policies = agent.settings, time.perf_counter(), {}, [], {"the agent": agent}
    names, width, _, success = start_state(s.env)
    if tree is not None:  # named by the depth --rules gave it, as rules.txt names it
        policies[f"the depth-{tree.max_depth or tree.get_depth()} rules"] = rules_agent(tree, agent)
    for box_name, w in (("reset box", width), ("4x box", 4 * width)):
        for name, policy in policies.items():
            starts, _, ended = maps[box_name, name] = start_map(policy, (np.full(4, -w), np.full(4, w)), MAP_POINTS)
            failed = ", ".join(f"{why} {n}" for why, n in collections.Counter(ended).items() if why != success)
            lines.append(f"{box_name} (+-{w:g} each input), {name}: {ended.count(success)} of {len(starts)} starts")
            lines[-1] += f" reach the {success}" + f" (failed: {failed})" * bool(failed)
    lines.append(f"mapped {len(maps)} x {len(starts)} starts in {time.perf_counter() - started:.1f} s")
    if out is not None:
        rows = [[*k, *x, e.total_return, len(e), y] for k, m in maps.items() for x, e, y in zip(*m, strict=True)]
        png, header = io.BytesIO(), ["box", "policy", *names, "return", "length", "ended"]
        map_figure(s.env, maps, s.max_steps or gym.spec(s.env).max_episode_steps).savefig(png, format="png")
        write_files({out / "map.csv": csv_text(header, rows), out / "map.png": png.getvalue()})
        lines[-1] += f"; wrote {out}/map.csv and map.png"
    if not quiet:
        print("\n".join(lines), flush=True)
    return lines


# =========================================================================================
# 15. Saving and loading
# =========================================================================================

AGENT_FORMAT = "udrl-agent-4"  # 4: JSON and plain arrays, f refit when loaded (3 held a skops model: refused)
AGENT_FILE = "agent.zip"
AGENT_LIMIT_MB = 32  # what --load reads of one file, inflated, at most (--max-agent-mb); the largest committed: 6.0
AGENT_MEMBERS = 32  # members of an agent file, at most (a network's: 19)
AGENT_EPISODES, AGENT_ROWS = 2048, 4096  # buffered episodes and table rows per MB that --load reads, at most
REFIT_ROWS, REFIT_CELLS = 10_000, 500_000  # rows and inputs x rows --load refits: rf 3 s, Taxi's gb 70 s, at most
MEMBER_NAME = r"agent\.json|buffer/(lengths|states|actions|rewards)\.npy|table/[Xy]\.npy|network/[\w.]{1,64}\.npy"
REMAKE = "make it again with the command that made it (the same seed makes the same agent)"


def save_agent(agent: Agent, path: Path | str) -> None:
    """One file, a zip of data that runs no code when it is read (see agent_bytes)."""
    write_atomically(Path(path), agent_bytes(agent))


def agent_bytes(agent: Agent) -> bytes:
    """The agent as a zip: agent.json (format, versions, settings, history, commands, times), buffer/*.npy (best episode
    first) and f as data: a refit's last table and random_state (table/*.npy), or the network's weights (not Adam's)."""
    a, f, arrays = agent, agent.model, {}
    meta = dict(format=AGENT_FORMAT, versions=library_versions(), settings=dataclasses.asdict(a.settings))
    meta.update(history=a.history, commands=a.episode_commands, seconds=a.seconds, env_steps=a.env_steps)
    if isinstance(f, TorchBehaviour):
        meta["network"] = dict(params=f.get_params(), classes=f.classes_.tolist(), n_features_in=f.n_features_in_)
        arrays.update({f"network/{key}.npy": value.numpy() for key, value in f.net_.state_dict().items()})
    elif f is not None and a.table is not None:  # a refit's table (an incremental learner of yours: no f)
        meta["refit"] = dict(random_state=int(a.table[2]))
        arrays.update({"table/X.npy": a.table[0], "table/y.npy": a.table[1]})
    if a.buffer is not None and (episodes := a.buffer.episodes):
        joined = {k: np.concatenate([getattr(e, k) for e in episodes]) for k in ("states", "actions", "rewards")}
        joined["actions"] = joined["actions"].astype(np.min_scalar_type(int(joined["actions"].max())))  # uint8
        joined["lengths"] = np.array([len(e) for e in episodes], dtype=np.int64)
        arrays.update({f"buffer/{k}.npy": joined[k] for k in ("lengths", "states", "actions", "rewards")})
    with zipfile.ZipFile(packed := io.BytesIO(), "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("agent.json", json.dumps(meta, default=lambda number: number.item()))  # numpy's scalars
        for name, array in arrays.items():
            with z.open(name, "w") as member:
                np.save(member, array, allow_pickle=False)
    return packed.getvalue()


def load_agent(path: Path | str, quiet: bool = False, limit_mb: float = AGENT_LIMIT_MB) -> Agent:
    """Read a file of save_agent's as anyone's: nothing in it imported or run, all checked first (at most `limit_mb` MB
    inflated; a problem: one line, UdrlError), then f fitted again on its table, or the network given its weights.
    Over 60 lines on purpose: every bound a hostile file meets, in the order it is read, to audit in one place."""
    path = Path(path)
    refused = lambda problem: UdrlError(f"--load: {shown(path, 200)}: {problem}; nothing in it was run")  # noqa: E731
    files = agent_members(path, int(limit_mb * 2**20), refused)
    meta = checked_meta(files.pop("agent.json", None), refused)
    s, fit = meta["settings"], meta.get("refit")
    with warnings.catch_warnings(action="ignore"), imports_not_from(path.parent):  # no warnings: a refusal is one line
        try:  # the environment's own modules, installed ones
            with contextlib.closing(make_env(s.env)) as env:
                n_state, n_actions = gym.spaces.flatdim(env.observation_space), int(env.action_space.n)
        except Exception as e:
            raise refused(f"its environment {s.env} cannot be made here ({type(e).__name__})") from None
        steps = s.max_steps or gym.spec(s.env).max_episode_steps or DEFAULT_MAX_STEPS  # as training capped them
        if s.learner not in LEARNERS:
            fix = f"udrl.LEARNERS['{shown(s.learner)}'] = (YourClassifier, 'about'), as the README shows"
            raise refused(f"its learner '{shown(s.learner)}' is not registered here: register it by that name ({fix})")
        if LEARNERS[s.learner].incremental != ("network" in meta) or ("network" in meta) == (fit is not None):
            raise refused(f"it holds no behaviour function that udrl can rebuild for its learner {s.learner!r}")
        agent = Agent(s, history=meta["history"], episode_commands=[tuple(c) for c in meta["commands"]])
        agent.seconds, agent.env_steps = meta["seconds"], meta["env_steps"]
        try:  # what its buffer can hold: the episodes training played, at most
            episodes = min(s.buffer_size, resolved(s).warm_up + len(agent.episode_commands), AGENT_EPISODES * limit_mb)
        except UdrlError as e:
            raise refused(str(e)) from None
        if any(name.startswith("buffer/") for name in files):  # the replay buffer again, best episode first
            lengths = array_from(files, "buffer/lengths.npy", "iu", (None,), refused, np.int64)
            if not (len(lengths) <= episodes and np.all((1 <= lengths) & (lengths <= steps))):
                raise refused("its buffer holds more episodes, or longer ones, than its settings allow")
            total = sum(lengths.tolist())  # Python's integers: no sum wraps around
            states = array_from(files, "buffer/states.npy", "f", (total, n_state), refused, np.float32)
            actions = array_from(files, "buffer/actions.npy", "iu", (total,), refused, np.int64)
            rewards = array_from(files, "buffer/rewards.npy", "f", (total,), refused, np.float64)
            ok = np.isfinite(states).all() and np.all((0 <= actions) & (actions < n_actions) & (abs(rewards) <= 1e9))
            if not ok:
                raise refused("its buffer holds states, actions or rewards that the environment cannot give")
            agent.buffer, ends = ReplayBuffer(s.buffer_size), np.cumsum(lengths)
            for start, end in zip(ends - lengths, ends, strict=True):
                agent.buffer.episodes.append(Episode(states[start:end], actions[start:end], rewards[start:end]))
        if fit is None:
            agent.model = network_from(meta["network"], files, n_state + 2, n_actions, refused)
        else:  # a refit's table: a row per buffered episode (segments 'all': per segment), X finite, y actions
            if agent.buffer is None:
                raise refused("it holds a refit's table but not the buffer it was drawn from")
            per_episode = steps * (steps + 1) // 2 if s.segments == "all" else 1  # its segments, or one
            most = min(len(agent.buffer) * per_episode, AGENT_ROWS * limit_mb, REFIT_ROWS, REFIT_CELLS // (n_state + 2))
            X = array_from(files, "table/X.npy", "f", (None, n_state + 2), refused, np.float64)
            y = array_from(files, "table/y.npy", "iu", (len(X),), refused, np.int64)
            if not (1 <= len(X) <= most and np.isfinite(X).all() and np.all((0 <= y) & (y < n_actions))):
                raise refused(f"its table is not a refit's ({len(X)} rows, at most {most}; {n_actions} actions)")
            checks = sklearn.config_context(skip_parameter_validation=s.learner in PAPER_LEARNERS)  # as train's
            try:
                with threadpool_limits(1), checks:
                    agent.model = fit_table(new_learner(s.learner, n_actions, fit["random_state"]), X, y)
                    greedy_actions(acting_policy(agent.model, s.acting), X[:1])  # it must act, as evaluate asks
            except Exception as e:  # a learner of the grader's that refuses the table (a k-NN of fewer rows than k)
                raise refused(f"its learner cannot be fitted on its table ({type(e).__name__}: {shown(e)})") from None
            agent.table = (X, y, fit["random_state"])
        agent.policy = acting_policy(agent.model, s.acting)
    if fit and (saved := meta["versions"]["scikit-learn"]) != sklearn.__version__ and not quiet:
        changed = f"{shown(path, 200)} was saved with scikit-learn {saved}, this is {sklearn.__version__}"
        print(f"note: {changed}: its f is fitted again here and may differ", file=sys.stderr)
    return agent


@contextlib.contextmanager
def imports_not_from(folder: Path):
    """sys.path without `folder` (nor "" if it is the working directory): a student's jax.py there is not imported."""
    saved = sys.path[:]
    sys.path[:] = [p for p in saved if Path(p or ".").resolve() != folder.resolve()]
    try:
        yield
    finally:
        sys.path[:] = saved


def shown(text, limit: int = 80) -> str:
    """Text from a file as it may reach a terminal: control characters escaped, at most `limit` long."""
    text = str(text)
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text[:limit]) + "..." * (len(text) > limit)


def agent_members(path: Path, limit: int, refused) -> dict:
    """An agent file's members (name -> bytes): at most `limit` bytes read and inflated, checked before more is read."""
    try:  # non-blocking: a FIFO opens at once, and is then refused unread
        handle = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except OSError as e:
        problem = "no such file" if e.errno == errno.ENOENT else f"it cannot be read ({e.strerror})"
        raise UdrlError(f"--load: {shown(path, 200)}: {problem}") from None
    if not stat.S_ISREG(os.fstat(handle).st_mode):
        os.close(handle)
        raise refused("it is not a file (a folder, a device, a FIFO or a socket)")
    try:
        with open(handle, "rb") as f:
            data = f.read(limit + 1) or b""  # None: a "file" with nothing to read yet (/proc/kmsg)
    except OSError as e:  # a regular file that cannot be read (/proc/self/mem)
        raise refused(f"it cannot be read ({e.strerror})") from None
    end, most = data[-22:], f"{limit / 2**20:.2g} MB"  # end: the zip's end record (save_agent's: no comment, no zip64)
    if data[:1] == b"\x80":
        raise refused(f"it is a pickle (an older udrl's agent.pkl), which can run any code when it is read; {REMAKE}")
    if len(data) > limit:
        raise refused(f"it is larger than {most}, more than a real agent holds (--max-agent-mb)")
    if not (data[:4] == b"PK\x03\x04" and end[:4] == b"PK\x05\x06" and data[-42:-38] != b"PK\x06\x07"):
        raise refused(f"it is not a saved udrl agent (expected an {AGENT_FILE} written by --out)")
    if int.from_bytes(end[10:12], "little") > AGENT_MEMBERS or int.from_bytes(end[12:16], "little") > 2**16:
        raise refused("its zip directory is longer than an agent file's")
    try:  # a refusal below is a UdrlError, not one of these
        z = zipfile.ZipFile(io.BytesIO(data))
        infos, names = z.infolist(), z.namelist()
        if {"model.skops", "model.pt", "buffer.npz"} & set(names):
            raise refused(f"it was written by an older udrl (format 3); {REMAKE}")
        if len(infos) > AGENT_MEMBERS or len(set(names)) < len(names):
            raise refused("its zip directory is longer than an agent file's, or names a member twice")
        if not all(re.fullmatch(MEMBER_NAME, name) for name in names):
            raise refused(f"its members are not udrl's ({shown(', '.join(names))})")
        for i in infos:  # a link (as unzip would make it) or a folder is no member save_agent writes
            if i.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED) or i.flag_bits & 1:
                raise refused(f"{i.filename} is encrypted or compressed as udrl does not (stored or deflated)")
            if stat.S_IFMT(i.external_attr >> 16) not in (0, stat.S_IFREG):
                raise refused(f"{i.filename} is a link or a folder, not a file's data")
        sizes = {info.filename: info.file_size for info in infos}
        if sum(sizes.values()) > limit or sizes.get("agent.json", 0) > limit // 8:
            raise refused(f"its members add up to more than {most} inflated, agent.json to an eighth (--max-agent-mb)")
        return {info.filename: z.open(info).read(info.file_size) for info in infos}
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, ValueError, OSError, RuntimeError) as e:
        raise refused(f"it is a damaged zip ({type(e).__name__})") from None


def json_number(text: str):
    """A number in agent.json: an int of 15 digits at most, or a finite float (json's parse_int, _float, _constant)."""
    value = int(text) if text.lstrip("-").isdigit() and len(text) <= 16 else float(text)
    if isinstance(value, float) and (not math.isfinite(value) or text.lstrip("-").isdigit()):
        raise ValueError("a number larger than udrl reads")
    return value


def checked_meta(data: bytes | None, refused) -> dict:
    """agent.json, read and checked: save_agent's keys only, each value of its kind and range, settings a run's."""
    try:  # NaN and Infinity through json_number too: refused
        meta = json.loads(data, parse_constant=json_number, parse_int=json_number, parse_float=json_number)
    except (TypeError, ValueError, RecursionError):
        raise refused("its agent.json is not JSON as save_agent writes it (no NaN; 15 digits at most)") from None
    if not isinstance(meta, dict) or meta.get("format") != AGENT_FORMAT:
        raise refused(f"it is not a saved udrl agent of this version (expected an {AGENT_FILE} written by --out)")
    keys, s = {"format", "versions", "settings", "history", "commands", "seconds", "env_steps"}, meta.get("settings")
    if not (keys <= set(meta) <= keys | {"refit", "network"} and type(s) is dict and set(s) == set(vars(Settings()))):
        raise refused("its agent.json does not hold what save_agent writes")
    numeric = lambda v: type(v) in (int, float)  # noqa: E731 (a bool is not a number here)
    if not (isinstance(s["env"], str) and s["env"] in gym.registry and ":" not in s["env"]):  # "m:Env" imports m
        raise refused(f"its environment {shown(s['env'])!r} is not one Gymnasium has registered (register yours first)")
    try:
        settings = Settings(**s).check()
        if not (isinstance(settings.learner, str) and all(map(numeric, (settings.epsilon, *settings.scales)))):
            raise TypeError
        if max(settings.scales) > 1e3:
            raise ValueError("a command scale above 1000")
    except (TypeError, ValueError, UdrlError) as e:
        raise refused(f"its settings are not a run's ({shown(e) or 'a value of the wrong type'})") from None
    history, commands, versions, seconds = meta["history"], meta["commands"], meta["versions"], meta["seconds"]
    ok = isinstance(history, list) and all(isinstance(r, dict) and list(r) == CURVE_COLUMNS for r in history)
    ok = ok and all(numeric(v) for r in history for v in r.values())
    ok = ok and [r["iteration"] for r in history] == list(range(1, min(len(history), settings.iterations) + 1))
    ok = ok and isinstance(commands, list) and len(commands) == len(history) * settings.episodes_per_iter
    ok = ok and all(isinstance(c, list) and len(c) == 2 and all(map(numeric, c)) and c[1] >= 1 for c in commands)
    ok = ok and all(abs(d_r) <= 1e12 and d_h <= 1e9 for d_r, d_h in commands)  # as rewards are bounded
    ok = ok and type(seconds) is dict and set(seconds) <= {"fit", "act", "env"} and all(map(numeric, seconds.values()))
    ok = ok and isinstance(versions, dict) and isinstance(versions.get("scikit-learn"), str)
    ok = ok and all(v is None or (isinstance(v, str) and re.fullmatch(r"[\w.+-]{1,40}", v)) for v in versions.values())
    refit, network = meta.get("refit", {}), meta.get("network", {})
    ok = ok and isinstance(refit, dict) and set(refit) <= {"random_state"} and isinstance(network, dict)
    ok = ok and (not refit or (type(refit["random_state"]) is int and 0 <= refit["random_state"] < 2**31))
    if not (ok and set(network) <= {"params", "classes", "n_features_in"} and type(meta["env_steps"]) is int):
        raise refused("its agent.json holds a value of the wrong kind or out of range")
    return {**meta, "settings": settings}


def array_from(files: dict, name: str, kinds: str, shape: tuple, refused, dtype) -> np.ndarray:
    """Member `name`, a .npy of numpy's dtype `kinds` ("f", "iu"; no objects) and `shape` (None: any), as `dtype`."""
    data, f = files.get(name), np.lib.format
    try:
        stream = io.BytesIO(data)
        read = {(1, 0): f.read_array_header_1_0, (2, 0): f.read_array_header_2_0}[f.read_magic(stream)]
        found, fortran, kind = read(stream)
        ok = kind.kind in kinds and kind.itemsize <= 8 and len(found) == len(shape)
        ok = ok and all(want in (None, n) for want, n in zip(shape, found, strict=True))
        if not (ok and math.prod(found) * kind.itemsize == len(data) - stream.tell()):
            raise ValueError
        array = np.frombuffer(data, kind, offset=stream.tell()).reshape(found, order="F" if fortran else "C")
    except Exception:  # numpy's own header parser fails in many ways on a crafted header
        raise refused(f"its {name} is missing, or not an array of the shape and kind udrl writes there") from None
    return array.astype(dtype, order="C")


def network_from(network: dict, files: dict, n_inputs: int, n_actions: int, refused) -> TorchBehaviour:
    """The fitted network again, from its parameters (agent.json's "network") and weights (network/*.npy), checked."""
    torch = imported_torch()
    try:
        params, classes = network["params"], network["classes"]
        ok = set(params) <= set(TorchBehaviour().get_params()) and network["n_features_in"] == n_inputs
        ok = ok and all(type(v) in (int, float) or v is None for v in params.values()) and isinstance(classes, list)
        ok = ok and all(type(c) is int for c in classes) and classes == sorted(set(classes))
        if not (ok and classes and set(classes) <= set(range(n_actions))):
            raise ValueError
        model = TorchBehaviour(**params)
        model.classes_, model.n_features_in_ = np.array(classes), n_inputs
        with torch.random.fork_rng(devices=[]):  # its weights are replaced: torch's random numbers stay as they were
            model.make_network()
        shapes = {f"network/{key}.npy": (key, tuple(v.shape)) for key, v in model.net_.state_dict().items()}
        if set(shapes) != {name for name in files if name.startswith("network/")}:
            raise ValueError
    except Exception as e:  # a missing key, a parameter of the wrong kind: many kinds
        raise refused(f"its network is malformed ({type(e).__name__})") from None
    weights = {key: array_from(files, name, "f", size, refused, np.float32) for name, (key, size) in shapes.items()}
    if not all(np.isfinite(w).all() for w in weights.values()):
        raise refused("its network is malformed (a weight that is not finite)")
    model.net_.load_state_dict({key: torch.from_numpy(w) for key, w in weights.items()})
    return model


# =========================================================================================
# 16. One run, start to finish
# =========================================================================================


def library_versions() -> dict:
    """Python's version and the libraries' (torch: None where it is not installed), without importing torch."""
    found = {"numpy": np.__version__, "scikit-learn": sklearn.__version__, "torch": None, "gymnasium": gym.__version__}
    with contextlib.suppress(importlib.metadata.PackageNotFoundError):
        found["torch"] = importlib.metadata.version("torch")
    return {"python": platform.python_version(), **found}


def machine(network: bool = True) -> dict:
    """What decides the vector kernels a run's numbers rest on (public APIs): numpy's SIMD extensions (baseline, found),
    torch's CPU capability, each BLAS and its core type; nn, gb and adaboost runs can differ where these do (README).
    torch's only for a network (network=True): no other learner calls it, and importing it costs each process seconds;
    None for the others, and where PyTorch is not installed."""
    simd, torch_cpu = np.show_config(mode="dicts")["SIMD Extensions"], None
    with contextlib.suppress(UdrlError):  # no PyTorch here: None
        torch_cpu = imported_torch().backends.cpu.get_cpu_capability() if network else None
    libraries = [i for i in threadpool_info() if i["user_api"] == "blas"]
    blas = [f"{i['internal_api']} {i.get('architecture') or ''}".strip() for i in libraries]
    return {"numpy_simd": [*simd.get("baseline", []), *simd.get("found", [])], "torch_cpu": torch_cpu, "blas": blas}


def dispatch(m: dict) -> str:
    """A run's machine (its result's "machine") as one string: 'X86_V2 X86_V3 | AVX2 | openblas Haswell', without the
    middle part, torch's, where the run did not call torch."""
    return " | ".join([" ".join(m["numpy_simd"]), *[m["torch_cpu"]] * bool(m["torch_cpu"]), ", ".join(m["blas"])])


def limit_threads() -> contextlib.ExitStack:
    """One thread for BLAS and OpenMP, torch's too (threadpoolctl limits those loaded, OMP_NUM_THREADS a torch imported
    later): for the rest of the process (a grid's worker), or, as `with limit_threads():`, until the block ends."""
    saved, stack = os.environ.get("OMP_NUM_THREADS"), contextlib.ExitStack()
    os.environ["OMP_NUM_THREADS"] = "1"
    stack.enter_context(threadpool_limits(1))
    if saved is None:
        stack.callback(os.environ.pop, "OMP_NUM_THREADS", None)
    else:
        stack.callback(os.environ.update, OMP_NUM_THREADS=saved)
    return stack


def format_seconds(seconds: float) -> str:
    minutes, seconds = divmod(round(seconds), 60)
    return f"{minutes}m{seconds:02d}s" if minutes else f"{seconds}s"


class ProgressLine:
    """train's `progress`: `iteration 37/500 | return 154.3 | command (171.2, 160.5) | 3.2 it/s | ETA 2m31s`, rewritten
    in place on a terminal ("\\r" and padding: old Windows consoles print ANSI codes), else once per 10% of the run; its
    pace: the last fifth of the iterations so far (at least 5). Edge case: where the newer half of that fifth took 10%
    more (or fewer) steps (episodes grow as CartPole learns, shrink in Acrobot), the ETA says so ("or more (...)")."""

    def __init__(self, stream=None):
        self.stream = stream  # None: sys.stderr as it is at each call (redirect_stderr sees it)
        self.in_place, self.width = (stream or sys.stderr).isatty(), 0  # width: of the line last printed in place

    def __call__(self, agent: Agent) -> None:
        i, total = agent.history[-1]["iteration"], agent.settings.iterations
        if not self.in_place and i % math.ceil(total / 10) and i != total:
            return
        end = "" if self.in_place and i != total else "\n"
        print(self.line(agent.history, total), end=end, file=self.stream or sys.stderr, flush=True)

    def line(self, history: list[dict], total: int) -> str:
        """The line for the curve rows so far (see CURVE_COLUMNS) of a run of `total` iterations."""
        row, i = history[-1], history[-1]["iteration"]
        window = min(max(5, i // 5), len(history) - 1)  # the last fifth of the run so far
        start = history[-1 - window] if window else {"seconds": 0.0}  # the first iteration: from the start
        rate = (window or i) / (row["seconds"] - start["seconds"])
        eta = f"ETA {format_seconds((total - i) / rate)}"
        if window >= 2 and i < total:
            h = window // 2
            newer, older = (history[-1 - k]["env_steps"] - history[-1 - k - h]["env_steps"] for k in (0, h))
            if newer > 1.1 * older or newer < older / 1.1:
                eta += " or more (episodes are lengthening)" if newer > older else " or less (episodes are shortening)"
        command = f"command ({row['desired_return']:.1f}, {row['desired_horizon']:.1f})"
        line = f"iteration {i}/{total} | return {row['return_mean']:.1f} | {command} | {rate:.2f} it/s | {eta}"
        if self.in_place:
            line, self.width = "\r" + line.ljust(self.width), len(line)
        return line


@contextlib.contextmanager
def run_lock(folder: Path):
    """One run at a time writes in `folder`: the block is given True while it holds folder/.lock (removed, then
    released, as the block ends), or False, holding nothing, if another process holds it. The system's lock (flock;
    LockFileEx on Windows) ends with its process: a killed run's file blocks no one. A run that opened the file just
    before it was removed finds it gone, and tries again, except where that cannot be seen (NFS; on Windows filelock
    removes the file only after releasing it: two runs starting at that instant could both hold one)."""
    lock = FileLock(folder / ".lock")
    try:
        lock.acquire(timeout=0)
    except Timeout:
        yield False
        return
    try:
        yield True
    finally:
        if isinstance(lock, UnixFileLock):  # Windows' lock, and the soft one where flock is missing, remove their own
            with contextlib.suppress(OSError):
                os.remove(folder / ".lock")
        lock.release()


def write_run(agent: Agent, out: Path, result: dict | None = None, save_model: bool = True) -> list[Path]:
    """A run's files as far as it got, returned: curve.csv, commands.csv (every exploratory episode's starting command:
    any evaluation rule can be recomputed from it), agent.zip (once f is fitted) and result.json (once evaluated)."""
    per_iteration = agent.settings.episodes_per_iter
    commands = ([k, k // per_iteration + 1, d_r, d_h] for k, (d_r, d_h) in enumerate(agent.episode_commands))
    files = {"curve.csv": csv_text(CURVE_COLUMNS, ([row[c] for c in CURVE_COLUMNS] for row in agent.history))}
    files["commands.csv"] = csv_text(["episode", "iteration", "desired_return", "desired_horizon"], commands)
    if result is not None:
        files["result.json"] = json.dumps(result, indent=1) + "\n"  # last: a run is done once it is there
    if saved := save_model and agent.model is not None:
        files = {AGENT_FILE: agent_bytes(agent), **files}
    out.mkdir(parents=True, exist_ok=True)
    write_files({out / name: data for name, data in files.items()})
    for older in ("rules.txt", "rules.csv", "importance.csv", "permutation.csv", *[AGENT_FILE] * (not saved)):
        (out / older).unlink(missing_ok=True)  # never an older run's agent, rules or importances beside this run's
    return [out / name for name in files]


def run_one(settings: Settings, out, quiet: bool, save_model=True, explained=False, rules=None, mapped=False) -> dict:
    """Train, evaluate, report, write (with `out`: write_run) and inspect (report_and_inspect) one run; returns its
    result. Ctrl-C keeps what was learnt (with `out`: the files so far, written and named); the interrupt goes on."""
    out = None if out is None else Path(out)  # a str will do
    if explained and out is None:
        raise UdrlError("explaining writes importance.csv and permutation.csv: give `out`, a folder for them")
    resolved(settings)  # a bad setting fails here, and a bad id below, before anything is written
    make_env(settings.env, settings.max_steps).close()
    agent = Agent(settings)  # None stays None (as result.json keeps it), the learner named as registered
    if not quiet and settings.max_steps is None and gym.spec(settings.env).max_episode_steps is None:
        print(f"note: {settings.env} has no time limit: episodes end at {DEFAULT_MAX_STEPS} steps (--max-steps)")
    start = time.perf_counter()
    try:
        train(agent, None if quiet else ProgressLine())
        train_seconds, command = time.perf_counter() - start, evaluation_command(agent)
        returns = evaluate(agent, command, settings.eval_episodes, evaluation_seed(settings))
    except KeyboardInterrupt:
        kept = " (use --out DIR to keep runs)"
        if out is not None:
            kept = "; wrote " + ", ".join(str(p) for p in write_run(agent, out, save_model=save_model))
        print(f"\ninterrupted after {len(agent.history)} of {settings.iterations} iterations{kept}", file=sys.stderr)
        raise
    result = dict(**evaluation_summary(settings, command, returns), settings=dataclasses.asdict(settings))
    seconds = {f"{k}_seconds": agent.seconds.get(k, 0.0) for k in ("fit", "act", "env")}
    result.update(env_steps=agent.env_steps, **seconds)
    now = time.perf_counter()
    result.update(eval_seconds=now - start - train_seconds, train_seconds=train_seconds, total_seconds=now - start)
    result.update(versions=library_versions(), machine=machine(network=isinstance(agent.model, TorchBehaviour)))
    if not quiet:
        print(report(result), flush=True)  # before the files: a full disk still shows what the run found
    if out is not None:
        write_run(agent, out, result, save_model)
    return report_and_inspect(result, agent, out, explained, quiet, rules, mapped)


def evaluate_saved(path: Path | str, grader: Settings, quiet: bool = False, limit_mb: float = AGENT_LIMIT_MB) -> tuple:
    """--load, run_one's twin for a saved agent: load, evaluate, report unless `quiet`; returns (agent, result). Graded
    as `grader` says (episodes, seed: seeded seed + 1, rule, command: graded_command) in the env's own time limit."""
    with contextlib.redirect_stderr(io.StringIO()) as notes:  # load_agent's note, printed once all is checked
        agent, g = load_agent(path, quiet, limit_mb), grader
    trained_with = agent.settings.seed
    graders = dict(seed=g.seed, eval_episodes=g.eval_episodes, eval_rule=g.eval_rule, eval_command=g.eval_command)
    agent.settings = dataclasses.replace(agent.settings, max_steps=None, **graders).check()
    command, seed = graded_command(agent, path), evaluation_seed(agent.settings)
    found = evaluation_summary(agent.settings, command, evaluate(agent, command, g.eval_episodes, seed))
    found |= dict(loaded_from=str(path), trained_seed=trained_with, eval_seed=seed)
    print(notes.getvalue(), end="", file=sys.stderr)
    if not quiet:
        print(report(found), flush=True)
    return agent, found


def graded_command(agent: Agent, path) -> tuple[float, float]:
    """The command a loaded agent is graded with: the grader's (--eval-command, or CartPole's fixed one), or the one
    the rule chooses from the file's training commands if its own buffer makes it plausible (a horizon of 1 to the
    environment's step limit, a return within the buffer's returns widened by their spread on either side)."""
    s, episodes = agent.settings, agent.buffer.episodes if agent.buffer else []
    if s.eval_command is not None or fixed_command(s.env):
        return evaluation_command(agent)
    give = "give the command to grade with: --eval-command R H"
    if not (agent.episode_commands and episodes):
        raise UdrlError(f"--load: {shown(path, 200)}: it holds no training commands or no buffer; {give}")
    (d_r, d_h), returns = evaluation_command(agent), [e.total_return for e in episodes]
    low, high, limit = min(returns), max(returns), gym.spec(s.env).max_episode_steps or DEFAULT_MAX_STEPS
    if not (2 * low - high <= d_r <= 2 * high - low and 1 <= d_h <= limit):
        found = f"its commands choose ({d_r:g}, {d_h:g}), which its buffer's returns ({low:g} to {high:g}) do not back"
        raise UdrlError(f"--load: {shown(path, 200)}: {found}; {give}")
    return d_r, d_h


def grade(paths: list[Path], grader: Settings, out: Path | None, quiet: bool, limit_mb: float = AGENT_LIMIT_MB) -> int:
    """--load of several files or a folder: each evaluated as evaluate_saved does (a refusal stops no other), a line per
    file as it is done, then the table and, with `out`, out/grades.csv. Returns 2 if any was refused, else 0."""
    columns = "file env learner trained_seed eval_seed eval_command eval_mean eval_std refused".split()
    rows, say = [], print if not quiet else lambda *args, **kwargs: None  # say: print, or nothing when quiet
    table = ["| file | env | learner | evaluation | command |", "|---|---|---|---|---|"]
    for path in paths:
        row, name = dict.fromkeys(columns, "") | dict(file=shown(path, 4096)), shown(path, 200)  # escaped, as printed
        try:
            r = evaluate_saved(path, grader, quiet=True, limit_mb=limit_mb)[1]
            row.update({k: r[k] for k in columns[1:5]}, eval_mean=round(r["eval_mean"], 2))
            row.update(eval_command=" ".join(f"{v:g}" for v in r["eval_command"]), eval_std=round(r["eval_std"], 2))
            graded = f"{r['eval_mean']:.2f} +- {r['eval_std']:.2f}"
            said = f"{r['env']} {r['learner']}: {graded}"
        except Exception as e:  # a UdrlError is the file's one line; anything else is named, and the rest go on
            row["refused"] = str(e) if isinstance(e, UdrlError) else f"--load: {name}: it failed ({type(e).__name__})"
            graded, said = "refused", "refused: " + row["refused"].removeprefix(f"--load: {name}: ")
        rows.append(row)
        say(f"{name}: {said}", flush=True)
        table.append(f"| {name} | {row['env']} | {row['learner']} | {graded} | {row['eval_command']} |")
    say("\n".join(table))
    if out is not None:
        write_files({out / "grades.csv": csv_text(columns, (r.values() for r in rows))})
    return 2 if any(r["refused"] for r in rows) else 0


def report_and_inspect(result: dict, agent: Agent, out, explained: bool, quiet: bool, rules=None, mapped=False) -> dict:
    """After an evaluation, as asked: explain (`explained`), distill_and_report (`rules`, depths), map_and_report."""
    say = print if not quiet else lambda *args, **kwargs: None  # print, or nothing when quiet
    if explained:
        say(explain(agent, out))
    if rules:
        say(f"distilling into trees of depth {', '.join(map(str, rules))} ...", file=sys.stderr, flush=True)
        tree = distill_and_report(agent, rules, out, quiet)[1]
    if mapped:
        map_and_report(agent, tree if rules else None, out, quiet)
    return result


def evaluation_summary(settings: Settings, command, returns: np.ndarray) -> dict:
    """What an evaluation found: the run's identity, the command and every return."""
    s, r = settings, returns
    found = dict(env=s.env, learner=s.learner, seed=s.seed, eval_command=list(command), eval_returns=r.tolist())
    return found | dict(eval_mean=float(r.mean()), eval_std=float(r.std()))


def report(result: dict) -> str:
    """The evaluation and where the time went, for a person to read."""
    r, (d_r, d_h) = result, result["eval_command"]
    text = f"{r['env']} / {r['learner']} / seed {r['seed']}: evaluation {r['eval_mean']:.2f} +- {r['eval_std']:.2f} "
    text += f"over {len(r['eval_returns'])} greedy episodes with command d_r={d_r:g}, d_h={d_h:g}"
    if "loaded_from" in r:
        text += f" (episodes seeded {r['eval_seed']}; trained with seed {r['trained_seed']})"
    if "train_seconds" in r:
        other = r["train_seconds"] - r["fit_seconds"] - r["act_seconds"] - r["env_seconds"]
        text += f"\ntime: {format_seconds(r['total_seconds'])} in all; training {r['train_seconds']:.1f}s = fitting "
        text += f"{r['fit_seconds']:.1f}s + acting {r['act_seconds']:.1f}s + environment {r['env_seconds']:.1f}s + "
        text += f"other {other:.1f}s; evaluation {r['eval_seconds']:.1f}s; {r['env_steps']} environment steps"
    return text


# =========================================================================================
# 17. The comparison: the paper's grid of environments x learners x seeds
# =========================================================================================


def run_dir(out: Path, settings: Settings) -> Path:
    return out / settings.env / settings.learner / f"seed{settings.seed}"


def grid_run(settings: Settings, out: Path, rules=None, learner=None) -> tuple[Settings, dict | None]:
    """One (env, learner, seed) of the grid, a worker's task: one thread, quiet, its agent kept; left (result None) if
    another grid holds its folder; with `rules`, distilled too. `learner`: its registry entry, which a worker lacks."""
    limit_threads()
    if learner is not None:
        LEARNERS[settings.learner] = learner
    run = run_dir(out, settings)
    run.mkdir(parents=True, exist_ok=True)
    with run_lock(run) as held:
        if not held:
            return settings, None
        for stale in run.glob("*.tmp"):  # an attempt that died half-way (a killed worker, a power cut)
            stale.unlink()
        kept = stored_result(run / "result.json")
        if kept is not None and (run / AGENT_FILE).exists():  # finished before, or by another grid meanwhile
            if rules and not (run / "rules.csv").exists():
                distill_and_report(load_agent(run / AGENT_FILE, quiet=True), rules, run, quiet=True)
            return settings, kept
        return settings, run_one(settings, run, quiet=True, rules=rules)


def stored_result(path: Path, quiet: bool = True) -> dict | None:
    """A run's result.json, None if there is none. The one policy for a damaged one (not JSON, or a --load's grade: no
    settings): taken as missing, in one line unless `quiet`; a resumed grid runs it again, summaries leave it out."""
    try:
        result, why = read_json(path), "not a training run's (it has no settings: a --load's?)"
    except FileNotFoundError:
        return None
    except ValueError:  # not UTF-8 (UnicodeDecodeError) or not JSON
        result, why = None, "corrupt (not JSON)"
    if isinstance(result, dict) and {"settings", "total_seconds"} <= result.keys():
        return result
    if not quiet:
        print(f"note: {path} is {why}: taken as missing (a grid runs it again)", file=sys.stderr)
    return None


def check_same_settings(result: dict, settings: Settings, path: Path) -> None:
    """A kept run must have been made with the grid's settings, or the summaries would mix two protocols. A setting
    that an older result.json lacks is taken to be its default."""
    now, defaults = (json.loads(json.dumps(dataclasses.asdict(s))) for s in (settings, Settings()))  # tuples as lists
    for name, value in now.items():
        if (stored := result["settings"].get(name, defaults[name])) != value:
            again = "resume with the same settings, or give another --out"
            raise UdrlError(f"{path} was made with --{name.replace('_', '-')} {stored}, this grid has {value}: {again}")


def cross_evaluated(runs: list[Settings]) -> bool:
    """Does a cell (its runs) get the authors' cross-evaluation: do its seeds have commands of their own?"""
    return len(runs) > 1 and runs[0].eval_command is None and not fixed_command(runs[0].env)


def cross_pairs(agent: Agent | Path, commands: dict, learner: tuple | None = None) -> list[dict]:
    """The authors' inference for Acrobot and LunarLander, one agent's share: the agent (or its agent.zip, `learner`
    registered first) with each seed's command (`commands`: seed -> command), seeded as its own evaluation was."""
    if learner is not None:
        LEARNERS[learner[0]] = learner[1]
    if isinstance(agent, Path):
        agent = load_agent(agent, quiet=True)
    s = agent.settings
    play = lambda c: evaluate(agent, c, s.eval_episodes, evaluation_seed(s)).tolist()  # noqa: E731
    return [dict(agent_seed=s.seed, command_seed=k, command=list(c), returns=play(c)) for k, c in commands.items()]


def runs_to_do(cells: dict, out: Path, rules, quiet: bool) -> tuple[list[Settings], int]:
    """The runs of `cells` (env, learner -> its runs) that a grid does, and how many only lack their rules: a run
    without a result.json (or a corrupt one), a kept run whose agent.zip is gone (a fresh clone) while its cell awaits
    its cross-evaluation, and with `rules` a kept run without rules.csv. A kept run of other settings is refused."""
    todo, to_distil = [], 0
    for runs in cells.values():
        awaits_cross = cross_evaluated(runs) and not run_dir(out, runs[0]).with_name("cross.json").exists()
        for s in runs:
            if (result := stored_result(run_dir(out, s) / "result.json", quiet)) is not None:
                check_same_settings(result, s, run_dir(out, s) / "result.json")
            lost = awaits_cross and not (run_dir(out, s) / AGENT_FILE).exists()
            if result is None or lost:
                todo.append(s)
            elif rules and not (run_dir(out, s) / "rules.csv").exists():
                todo.append(s)
                to_distil += 1
    return todo, to_distil


def importable(learner: Learner) -> bool:
    """Can a worker process import this learner's factory by name (not a lambda, a local one, a notebook's __main__)?"""
    make = getattr(learner.make, "func", learner.make)  # a functools.partial's function
    main, local = sys.modules.get("__main__"), "<" in getattr(make, "__qualname__", "<")  # local: <lambda>, <locals>
    return not local and not (getattr(make, "__module__", None) == "__main__" and not hasattr(main, "__file__"))


def run_grid(base: Settings, envs, learners, seeds, out: Path, jobs: int, quiet: bool, scheduler=None, rules=None):
    """Every (env, learner, seed) as a task of one executor (grid_tasks), then the summaries; resumable (runs_to_do).
    The executor: the Dask cluster's at `scheduler` (`out` a folder its workers all see), else `jobs` processes, started
    afresh as on Windows (spawn), or this process (InProcess) for one job or a learner no worker can import."""
    out, cells = Path(out), collections.defaultdict(list)  # (env, learner) -> its runs, a seed each
    for s in (dataclasses.replace(base, env=e, learner=n, seed=k) for e in envs for n in learners for k in seeds):
        cells[s.env, s.learner].append(dataclasses.replace(s, learner=resolved(s).learner))  # checked, as registered
    todo, to_distil = runs_to_do(cells, out, rules, quiet)
    say = (lambda text: None) if quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    for name in (n for n in learners if jobs > 1 and scheduler is None and not importable(LEARNERS[n])):
        say(f"note: learner {name!r} is a lambda, a local function or defined in a notebook, which worker processes "
            "cannot import: the grid runs here, one run at a time")  # fmt: skip
        jobs = 1
    if scheduler is None:
        spawn, client, where = multiprocessing.get_context("spawn"), None, f"{jobs} at a time"
        executor = InProcess() if jobs == 1 else concurrent.futures.ProcessPoolExecutor(jobs, mp_context=spawn)
    else:
        client = dask_client(scheduler)
        workers = len(client.nthreads())
        executor, where = client.get_executor(pure=False), f"on the cluster at {scheduler} ({workers} workers)"
    total = sum(map(len, cells.values()))
    kept, distil = total - len(todo) + to_distil, f", {to_distil} to distil" if to_distil else ""
    say(f"grid: {total} runs, {kept} already on disk, {len(todo) - to_distil} to go{distil}, {where}")
    tasks = {}  # task -> its run (None: a cross-evaluation's), while not done
    try:
        grid_tasks(cells, todo, out, executor, tasks, None if client else jobs, rules, say)
    except Exception as e:  # a cluster's failure is one line; UdrlError and Ctrl-C (not an Exception) as they are
        if client is None or isinstance(e, UdrlError):
            raise
        raise UdrlError(f"--scheduler: the cluster failed the grid ({type(e).__name__}: {e})") from None
    finally:
        for task in tasks:
            task.cancel()
        executor.shutdown(wait=not tasks)
        if client is not None:
            client.close()
    summarize(out, quiet)
    say(f"wrote {out}/summary.csv, summary.md, and per environment <env>.csv and <env>.png")


def grid_tasks(cells: dict, todo: list, out: Path, executor, tasks: dict, jobs: int | None, rules, say) -> None:
    """run_grid's tasks, submitted to `executor` and awaited: the runs `todo`, `jobs` at a time (None: all at once),
    and as soon as a cell's runs are done, its cross-evaluation where it has one (cross_evaluated): a task per agent
    (cross_pairs), written to cross.json once all are done; from then on the cell needs its agents no more."""
    left = collections.Counter((s.env, s.learner) for s in todo)  # each cell's runs still to finish
    total, crossing, start, queue = sum(map(len, cells.values())), {}, time.perf_counter(), list(todo)
    running = lambda: sum(s is not None for s in tasks.values())  # noqa: E731 (the runs submitted, not yet done)

    def submit_runs():  # `jobs` runs at a time here (each a process's), all at once to a cluster
        while queue and (jobs is None or running() < jobs):
            s = queue.pop(0)
            tasks[executor.submit(grid_run, s, out, rules, LEARNERS[s.learner])] = s

    def cross_evaluate_when_ready(cell):
        runs = cells[cell]
        if left[cell] == 0 and cross_evaluated(runs) and not run_dir(out, runs[0]).with_name("cross.json").exists():
            commands = {s.seed: read_json(run_dir(out, s) / "result.json")["eval_command"] for s in runs}
            agents = [run_dir(out, s) / AGENT_FILE for s in runs]
            learner = (runs[0].learner, LEARNERS[runs[0].learner])
            crossing[cell] = [executor.submit(cross_pairs, agent, commands, learner) for agent in agents]
            tasks.update(dict.fromkeys(crossing[cell]))

    for cell in cells:
        cross_evaluate_when_ready(cell)
    submit_runs()
    while tasks:
        finished, _ = concurrent.futures.wait(tasks, return_when=concurrent.futures.FIRST_COMPLETED)
        for task in finished:
            if tasks.pop(task) is None:
                continue
            settings, result = task.result()
            if result is None:
                say(f"skipped {run_dir(out, settings)}: another grid is running it")
                continue
            left[settings.env, settings.learner] -= 1
            done = len(todo) - len(queue) - running()
            eta = format_seconds((time.perf_counter() - start) / done * (len(todo) - done))
            last = f"{result['env']} {result['learner']} seed {result['seed']} -> {result['eval_mean']:.2f}"
            took = format_seconds(result["total_seconds"])
            say(f"runs {total - len(todo) + done}/{total} | last: {last} in {took} | ETA {eta}")
            cross_evaluate_when_ready((settings.env, settings.learner))
        for cell, pairs in list(crossing.items()):
            if all(task.done() for task in pairs):
                found = {"pairs": [pair for task in crossing.pop(cell) for pair in task.result()]}
                write_atomically(run_dir(out, cells[cell][0]).with_name("cross.json"), json.dumps(found) + "\n")
                say(f"cross-evaluated {' '.join(cell)}: {len(pairs)} agents x {len(pairs)} commands")
        submit_runs()


class InProcess(concurrent.futures.Executor):
    """A grid's executor for --jobs 1: each task runs here, when it is submitted (Ctrl-C reaches it)."""

    def submit(self, fn, /, *args):
        task = concurrent.futures.Future()
        try:
            task.set_result(fn(*args))
        except Exception as e:
            task.set_exception(e)
        return task


CLUSTER_TIMEOUT = 60  # seconds: how long a grid waits for a cluster to show that it can run udrl


def dask_client(address: str):
    """A client of the Dask cluster whose scheduler is at `address` (see the README), checked: udrl.py is sent to the
    scheduler and every worker (Client.upload_file), so none needs a checkout; within CLUSTER_TIMEOUT s a worker must
    join, and each, the scheduler too, have this machine's library versions; else one UdrlError, never a silent wait."""
    try:
        from distributed import Client
    except ImportError:
        raise UdrlError("--scheduler needs Dask's distributed: pip install distributed") from None
    try:
        client = Client(address, timeout=f"{min(CLUSTER_TIMEOUT, 10)}s")
    except (OSError, TimeoutError, ValueError) as e:
        raise UdrlError(f"--scheduler: no Dask scheduler answers at {address!r} ({e})") from None
    try:
        client.wait_for_workers(1, timeout=CLUSTER_TIMEOUT)
    except TimeoutError:
        client.close()
        waited = f"no worker joined the cluster at {address} within {CLUSTER_TIMEOUT} s"
        raise UdrlError(f"--scheduler: {waited}: start `dask worker {address}` on the lab's machines") from None
    same = "install the same requirements.txt on every machine"
    try:  # load=False: each imports it when it first needs it (a reload could replace live classes)
        client.upload_file(str(Path(__file__).resolve()), load=False)
        found = {"the scheduler": client.run_on_scheduler(library_versions)}  # udrl's own, imported there
        found.update({f"worker {w}": v for w, v in client.run(library_versions).items()})
    except Exception as e:
        client.close()
        failed = f"the cluster at {address} cannot run udrl ({type(e).__name__}: {e})"
        raise UdrlError(f"--scheduler: {failed}; {same}") from None
    minor = lambda versions: {**versions, "python": versions["python"].rsplit(".", 1)[0]}  # noqa: E731
    for where, versions in found.items():  # 3.11.7 and 3.11.9 pickle alike
        for name, version in minor(library_versions()).items():
            if (theirs := minor(versions).get(name)) != version:
                client.close()
                raise UdrlError(f"--scheduler: {where} has {name} {theirs}, this machine {version}: {same}")
    return client


# The summaries, from the runs on disk. The paper's Table 4 as printed: env -> learner -> (mean, std) of 100 greedy
# episodes (its LunarLander is v2, removed from Gymnasium 1.x; v3 is the same task with bug fixes).
# fmt: off
PAPER_TABLE4 = {
    "CartPole-v0": dict(nn=(199.93, 0.255), rf=(188.25, 13.82), et=(181.56, 31.63), adaboost=(168.61, 31.02),
                        gb=(199.27, 4.06), knn=(85.11, 50.3)),
    "Acrobot-v1": dict(nn=(-75.0, 15.36), rf=(-100.05, 62.8), et=(-100.0, 93.72), adaboost=(-109.0, 63.7),
                       gb=(-100.0, 34.71), knn=(-160.5, 36.66)),
    "LunarLander-v3": dict(nn=(-157.04, 71.26), rf=(-54.74, 96.22), et=(-127.79, 49.19), adaboost=(-108.26, 80.71),
                           gb=(-76.96, 89.69), knn=(-128.47, 47.49)),
}
# fmt: on

SUMMARY_KEY = """
Each cell: pooled / authors' statistic [paper]. pooled: the mean over all seeds' greedy episodes, each agent
with its own command (the number to quote). authors' statistic: as the authors' scripts computed Table 4: on
CartPole the median of the seeds' means; elsewhere the median of the best of all (agent, command) pairs by
their composite score, a selection that favours the reporter. ✓: at or above the paper. [-]: the paper
has no value there.

At or above the paper: pooled {pooled} of {compared} cells, authors' statistic {authors} of {compared}.

| env | learner | seeds | pooled mean +- std | authors' statistic | paper (Table 4) |
|---|---|---|---|---|---|"""


def authors_score(returns) -> float:
    """The composite score by which the authors' script picks one (agent, command) pair:
    0.5 (median + s) + 0.1 (mean + s) + 1 / (1 + 0.3 std) + 1 / (1 + 0.1 (max - min)), with s = 1000 where the median is
    negative. Taken as written: a pair whose median is negative outranks every pair whose median is positive."""
    r = np.asarray(returns, dtype=np.float64)
    median = np.median(r)
    s = 1000.0 if median < 0 else 0.0
    return 0.5 * (median + s) + 0.1 * (r.mean() + s) + 1 / (1 + 0.3 * r.std()) + 1 / (1 + 0.1 * (r.max() - r.min()))


def summarize(out: Path, quiet: bool = False) -> None:
    """The summaries from the runs on disk (stored_runs): summary.csv (summary_row), summary.md (summary_table), and per
    environment <env>.csv and <env>.png: each learner's training return per iteration, mean and std over seeds."""
    runs = stored_runs(out, quiet)
    recorded = [r["machine"] for found in runs.values() for r, _ in found if r.get("machine")]  # none: older runs
    numpy_blas = {dispatch(m | dict(torch_cpu=None)) for m in recorded}
    torch_cpus = {m["torch_cpu"] for m in recorded} - {None}  # None: a run that never called torch
    if (len(numpy_blas) > 1 or len(torch_cpus) > 1) and not quiet:
        machines = collections.Counter(dispatch(m) for m in recorded)
        kinds = "; ".join(f"{kind}: {n} run{'s' * (n > 1)}" for kind, n in machines.most_common())
        note = f"note: {out} mixes machines that dispatch differently ({kinds}): nn, gb, adaboost may differ"
        print(note, file=sys.stderr)
    paper_order = {env: i for i, env in enumerate(PAPER_TABLE4)}
    envs = sorted({env for env, _ in runs}, key=lambda env: (paper_order.get(env, len(paper_order)), env))
    found = {learner for _, learner in runs}  # the registry's order first, then any it does not know (homework)
    learners = [name for name in learner_names() if name in found] + sorted(found - set(learner_names()))
    rows = [summary_row(out, env, name, runs[env, name]) for env in envs for name in learners if (env, name) in runs]
    summary_csv = csv_text(list(rows[0]), (r.values() for r in rows))
    write_files({out / "summary.csv": summary_csv, out / "summary.md": summary_table(rows)})
    for env in envs:
        curves = {}  # learner -> its seeds' training returns (seeds, iterations)
        for learner in learners:
            if found := runs.get((env, learner)):
                length = min(len(c) for _, c in found)  # runs still growing are cut to the shortest
                curves[learner] = np.array([[float(row["return_mean"]) for row in c[:length]] for _, c in found])
        length = min(len(c[0]) for c in curves.values())
        stats = [f(c[:, :length], axis=0) for c in curves.values() for f in (np.mean, np.std)]
        header = ["iteration"] + [f"{name}_{stat}" for name in curves for stat in ("mean", "std")]
        table = ([i + 1, *(round(float(s[i]), 3) for s in stats)] for i in range(length))
        write_atomically(out / f"{env}.csv", csv_text(header, table))
        plot_curves(env, curves, out / f"{env}.png")


def stored_runs(out: Path, quiet: bool = False) -> dict:
    """The runs on disk under out: (env, learner) -> [(result.json, curve.csv's rows)], one per seed. A run whose
    result.json is corrupt (stored_result) or whose curve.csv is missing is left out, in one line unless `quiet`."""
    runs = collections.defaultdict(list)
    for path in sorted(out.glob("*/*/seed*/result.json")):
        if (result := stored_result(path, quiet)) is None:
            continue
        if not (path.parent / "curve.csv").exists():
            if not quiet:
                print(f"note: {path.parent} has no curve.csv: left out of the summaries", file=sys.stderr)
            continue
        with open(path.parent / "curve.csv", newline="", encoding="utf-8") as f:
            runs[result["env"], result["learner"]].append((result, list(csv.DictReader(f))))
    if not runs:
        raise UdrlError(f"--summarize: no runs under {out} (expected {out}/<env>/<learner>/seed<k>/result.json)")
    return runs


def summary_row(out: Path, env: str, learner: str, found: list) -> dict:
    """One (env, learner)'s line of summary.csv, from its runs (stored_runs) and cross.json. Its authors' statistic is
    the paper's Table 4's, as the authors' scripts compute it: with a cross-evaluation, the median +- std of the best
    (agent, command) pair by authors_score (best of 25, which favours the reporter); else the median of seed means."""
    results = sorted((r for r, _ in found), key=lambda r: r["seed"])
    returns, cross = np.concatenate([r["eval_returns"] for r in results]), out / env / learner / "cross.json"
    row = dict(env=env, learner=learner, seeds=" ".join(str(r["seed"]) for r in results))
    row.update(eval_mean=round(float(returns.mean()), 2), eval_std=round(float(returns.std()), 2))
    row.update(seed_means=" ".join(f"{r['eval_mean']:.2f}" for r in results))
    pairs = read_json(cross)["pairs"] if cross.exists() else None
    if pairs:
        best = max(pairs, key=lambda pair: authors_score(pair["returns"]))
        selected, c = np.asarray(best["returns"]), best["command"]
        pair = f"agent {best['agent_seed']}, command {best['command_seed']} ({c[0]:g},{c[1]:g})"
        row.update(authors_rule=f"best of {len(pairs)} pairs", authors_value=round(float(np.median(selected)), 2))
        row.update(authors_std=round(float(selected.std()), 2), authors_pair=pair)
    else:
        median = round(float(np.median([r["eval_mean"] for r in results])), 2)
        row.update(authors_rule="median of seed means", authors_value=median, authors_std=None, authors_pair=None)
    row.update(eval_commands=" ".join(f"({r['eval_command'][0]:g},{r['eval_command'][1]:g})" for r in results))
    row.update(mean_wall_seconds=round(float(np.mean([r["total_seconds"] for r in results])), 1))
    paper = PAPER_TABLE4.get(env, {}).get(learner, (None, None))
    return row | dict(paper_mean=paper[0], paper_std=paper[1])


def summary_table(rows: list[dict]) -> str:
    """summary.md: a grid of the cells (pooled / authors' statistic [paper], ✓ where ours is at or above the paper's),
    SUMMARY_KEY (what they mean, how many reach the paper), then a row per cell with the details (stds, the pair)."""
    reach, compared, cell, details = collections.Counter(), 0, {}, []
    for r in rows:
        marks = {}
        for name, value in (("pooled", r["eval_mean"]), ("authors", r["authors_value"])):
            at_paper = r["paper_mean"] is not None and value >= r["paper_mean"]
            marks[name], reach[name] = " ✓" * at_paper, reach[name] + at_paper
        compared += r["paper_mean"] is not None
        bracket = " [-]" if r["paper_mean"] is None else f" [{r['paper_mean']:.2f}]"
        shown_in_grid = f"{r['eval_mean']:.2f}{marks['pooled']} / {r['authors_value']:.2f}{marks['authors']}{bracket}"
        cell[r["env"], r["learner"]] = shown_in_grid
        authors = f"{r['authors_value']:.2f}" + (f" +- {r['authors_std']:.2f}" if r["authors_std"] is not None else "")
        authors += f" ({r['authors_rule']}{'; ' + r['authors_pair'] if r['authors_pair'] else ''})"
        paper = "-" if r["paper_mean"] is None else f"{r['paper_mean']:.2f} +- {r['paper_std']:.2f}"
        pooled, seeds = f"{r['eval_mean']:.2f} +- {r['eval_std']:.2f}{marks['pooled']}", len(r["seeds"].split())
        details.append(f"| {r['env']} | {r['learner']} | {seeds} | {pooled} | {authors}{marks['authors']} | {paper} |")
    envs, learners = list(dict.fromkeys(r["env"] for r in rows)), list(dict.fromkeys(r["learner"] for r in rows))
    lines = ["| learner | " + " | ".join(envs) + " |", "|---" * (len(envs) + 1) + "|"]
    for learner in learners:
        lines.append(f"| {learner} | " + " | ".join(cell.get((env, learner), "not run") for env in envs) + " |")
    key = SUMMARY_KEY.format(pooled=reach["pooled"], authors=reach["authors"], compared=compared)
    return "\n".join([*lines, key, *details]) + "\n"


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """The mean of each value and the (up to) window - 1 before it: defined from the first value on."""
    total = np.concatenate([[0.0], np.cumsum(values)])
    n = np.minimum(np.arange(1, len(values) + 1), window)
    return (total[1:] - total[np.arange(1, len(values) + 1) - n]) / n


def plot_curves(env: str, curves: dict, path: Path, smooth: int = 10) -> None:
    """Training return per iteration, mean over seeds (a moving average over `smooth`
    iterations), with a band of +- one std over seeds: the paper's Figure 3. Sized for a slide:
    1280 x 720 px, its smallest text 12 pt (27 px)."""
    from matplotlib.figure import Figure  # a bare Figure: no pyplot state, no backend switched

    fig = Figure(figsize=(8, 4.5), dpi=160)  # 1280 x 720 px, a 16:9 slide's width
    ax = fig.subplots()
    for name, c in curves.items():
        mean, std, x = c.mean(axis=0), c.std(axis=0), np.arange(1, c.shape[1] + 1)
        (line,) = ax.plot(x, moving_average(mean, smooth), label=f"{name} ({len(c)} seed{'s' * (len(c) > 1)})")
        band = [moving_average(mean + sign * std, smooth) for sign in (-1, 1)]  # smoothed as the line is
        ax.fill_between(x, *band, color=line.get_color(), alpha=0.12, linewidth=0)
    ax.set_title(f"{env}: training return, mean over seeds", fontsize=14)
    ax.set_xlabel("iteration", fontsize=12)
    ax.set_ylabel(f"return ({smooth}-iteration moving average)", fontsize=12)
    ax.tick_params(labelsize=12)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=12, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)  # beside the curves
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png")
    write_atomically(path, png.getvalue())


# =========================================================================================
# 18. The command line
# =========================================================================================


class Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line (and exit status 2), not the usage block."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def positive_int(text: str) -> int:
    if not text.strip().lstrip("+").isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}")
    return int(text)


def depths(text: str) -> list[int]:
    """--rules: depths of 1 or more, separated by commas."""
    try:
        return list(dict.fromkeys(positive_int(part) for part in text.split(",")))
    except argparse.ArgumentTypeError:
        expected = "expected depths of 1 or more, separated by commas (1,2,3)"
        raise argparse.ArgumentTypeError(f"{expected}, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    learners = "\n".join(f"  {name:9s} {LEARNERS[name].about}" for name in learner_names())
    parser = Parser(
        prog="udrl.py",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train an Upside-Down RL agent whose behaviour function f(state, d_r, d_h) -> action\n"
        "is a classifier, then evaluate it greedily with one fixed command.",
        epilog=f"learners:\n{learners}\n\nexamples:\n"
        "  python udrl.py --env CartPole-v1 --learner rf\n"
        "  python udrl.py --env CartPole-v0 --learner et --iterations 100 --out runs/et\n"
        "  python udrl.py --load runs/et/agent.zip --eval-command 150 150\n"
        "  python udrl.py --env CartPole-v0 Acrobot-v1 LunarLander-v3 --learner all --seeds 5 \\\n"
        "                 --jobs 2 --out results       # the paper's comparison (resumable)\n"
        "  python udrl.py --summarize results          # rebuild its tables and plots\n\n"
        "The defaults are the protocol behind the paper's numbers: 50 random episodes, then 500\n"
        "iterations of (refit f on the 700 best episodes, sample a command from the 75 best,\n"
        "collect 15 episodes with epsilon = 0.2, or sampling the network's softmax), then 100 greedy\nepisodes.",
    )
    for f in dataclasses.fields(Settings):  # one flag per setting, its help text from the field
        several, kind = f.name in ("env", "learner"), f.type.split(" |")[0]  # several: a grid; "int | None" -> "int"
        parser.add_argument(
            "--" + f.name.replace("_", "-"),
            default=[f.default] if several else f.default,
            help=f.metadata["help"] + ("" if f.default is None else f" (default: {f.default})"),
            choices=f.metadata["choices"],
            metavar=f.metadata["metavar"] or (None if f.metadata["choices"] else "N"),
            nargs="+" if several else 2 if kind.startswith("tuple") else None,
            type={"int": int, "float": float}.get(kind, float if kind.startswith("tuple") else str),
        )
    out = "write curve.csv, commands.csv, result.json and agent.zip here (one run at a time)"
    parser.add_argument("--out", type=Path, metavar="DIR", help=out)
    load = "evaluate saved agents, anyone's: an agent.zip, several, or a folder of them (then one line each, a table, "
    load += "DIR/grades.csv with --out, exit status 2 if any was refused). Each is checked, nothing in it run, and its "
    load += "f fitted again from its data by the learner registered under its name; its evaluation takes --seed "
    load += "(episodes seeded N + 1), --eval-episodes, --eval-rule and --eval-command from here, not from the file"
    parser.add_argument("--load", type=Path, nargs="+", metavar="FILE", help=load)
    most = f"with --load: the most a file may hold inflated, in MB (default: {AGENT_LIMIT_MB}; the committed agents "
    most += "hold 6.0 at most)"
    parser.add_argument("--max-agent-mb", type=float, default=AGENT_LIMIT_MB, metavar="MB", help=most)
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    explain = "with --out: per-state importance along one greedy episode (DIR/importance.csv, tree learners) and "
    explain += "permutation importance (DIR/permutation.csv, all learners), with the inputs ranked"
    parser.add_argument("--explain", action="store_true", help=explain)
    rules = "distil the agent into a decision tree per depth (e.g. 1,2,3,4); print the rules of the smallest that keeps"
    rules += " its return (within 5%%) and obedience (error <= agent's + 5%% of it); with --out, DIR/rules.txt, .csv"
    parser.add_argument("--rules", type=depths, metavar="DEPTH[,DEPTH...]", help=rules)
    where = "from which starts does it fail? The agent (and the rules --rules chose) played from a grid of 625 starts "
    where += "over the reset box and over one 4x wider (CartPole, Acrobot); with --out, DIR/map.csv and map.png. "
    where += "A grid is evidence, not a proof: a failing start can lie between its points"
    parser.add_argument("--map", action="store_true", help=where)
    grid_about = "Several --env or --learner values, 'all' learners, or --seeds run every combination, each in "
    grid_about += "DIR/<env>/<learner>/seed<k>/, then write DIR/summary.csv, summary.md, <env>.csv, <env>.png."
    grid = parser.add_argument_group("the comparison grid", grid_about)
    grid.add_argument("--seeds", type=positive_int, metavar="N", help="run seeds --seed, --seed+1, ... (paper: 5)")
    grid.add_argument("--jobs", type=positive_int, default=1, metavar="N", help="runs at a time (default: 1)")
    grid.add_argument("--summarize", type=Path, metavar="DIR", help="only rebuild the summaries of DIR from disk")
    scheduler = "run the grid on a Dask cluster, e.g. tcp://lab-pc-1:8786 (see the README), instead of --jobs"
    grid.add_argument("--scheduler", metavar="ADDRESS", help=scheduler)
    return parser


def check_out(out: Path) -> None:
    """--out: a folder that exists or can be made, and can be written to; checked before training."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=out).close()
    except FileExistsError:
        raise UdrlError(f"--out {out} is a file; give a folder (it is made if missing)") from None
    except OSError as e:
        raise UdrlError(f"--out {out}: cannot write there ({e.strerror})") from None


def hold_out(out: Path | None, held: contextlib.ExitStack) -> None:
    """--out of one run or of --load, held until `held` closes (see run_lock): one line if another run writes there."""
    if out is not None and not held.enter_context(run_lock(out)):
        wait = "wait for it to end, or give another --out"
        raise UdrlError(f"--out {out}: another run is writing there (it holds {out / '.lock'}); {wait}")


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit status (2 for a user's mistake, 130 for Ctrl-C)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: a usage mistake (its line printed) or --help, returned as from any mistake
        return e.code
    held = limit_threads()  # put back when main returns (a script that calls it keeps its own), and --out's lock
    try:
        if args.rules and args.quiet and args.out is None:
            raise UdrlError("--rules with --quiet prints no rules: give --out DIR for rules.txt, or drop --quiet")
        if args.summarize is not None:
            summarize(args.summarize, args.quiet)
            if not args.quiet:
                print(f"wrote {args.summarize}/summary.csv, summary.md and the curves")
            return 0
        if args.explain and args.out is None:
            raise UdrlError("--explain needs --out DIR for its importance.csv and permutation.csv")
        if args.map and args.load is None:
            start_state(args.env[0])  # an environment whose start state cannot be set: refused before training
        if args.out is not None:
            check_out(args.out)
        if args.load is not None:
            return load_command(args, parser, held)
        every = any(name.lower() == "all" for name in args.learner)
        if every and len(args.learner) > 1:
            raise UdrlError("--learner all means the paper's six: give it alone, or name the learners to run")
        learners = PAPER_LEARNERS if every else list(dict.fromkeys(map(learner_name, args.learner)))
        values = {f.name: getattr(args, f.name) for f in dataclasses.fields(Settings)}
        settings = Settings(**{**values, "env": args.env[0], "learner": learners[0]})
        resolved(settings)  # a bad setting fails here, before any environment is made
        for env_id in args.env:
            make_env(env_id, settings.max_steps).close()  # fail early, before any training, on a bad env
        if len(args.env) == 1 and len(learners) == 1 and args.seeds is None:
            if args.scheduler is not None or args.jobs > 1:
                flag = "--scheduler sends" if args.scheduler is not None else "--jobs runs"
                raise UdrlError(f"{flag} a grid's runs side by side: give --seeds N (or several --env or --learner)")
            hold_out(args.out, held)
            run_one(settings, args.out, args.quiet, explained=args.explain, rules=args.rules, mapped=args.map)
            return 0
        if args.out is None:
            raise UdrlError("a grid (several envs, learners or --seeds) needs --out DIR for its runs")
        if args.explain or args.map:
            flag = "--explain explains" if args.explain else "--map maps"
            raise UdrlError(f"{flag} one run: give one --env and one --learner, without --seeds")
        seeds = range(settings.seed, settings.seed + (args.seeds or 1))
        run_grid(settings, args.env, learners, seeds, args.out, args.jobs, args.quiet, args.scheduler, args.rules)
        return 0
    except UdrlError as e:
        print(f"udrl.py: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except OSError as e:  # a full disk where write_atomically does not write (a plot, a log)
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        print(f"udrl.py: error: the disk is full: {e.filename or 'a file'} could not be written", file=sys.stderr)
        return 2
    finally:
        held.close()


def load_command(args: argparse.Namespace, parser: argparse.ArgumentParser, held: contextlib.ExitStack) -> int:
    """main's --load: evaluate_saved for one file, grade for several; a flag that would change the agent is refused."""
    kept = "eval_command eval_episodes eval_rule seed load out explain quiet rules map max_agent_mb".split()
    given = ["--" + k.replace("_", "-") for k, v in vars(args).items() if k not in kept and v != parser.get_default(k)]
    if given:
        raise UdrlError(f"--load evaluates the agent as trained: {', '.join(given)} cannot change it")
    if not 0 < args.max_agent_mb < math.inf:  # nan too
        raise UdrlError(f"--max-agent-mb: expected a positive number of MB, got {args.max_agent_mb:g}")
    grader = Settings(**{k: getattr(args, k) for k in ("seed", "eval_episodes", "eval_rule", "eval_command")}).check()
    hold_out(args.out, held)
    if len(args.load) > 1 or args.load[0].is_dir():
        if args.explain or args.rules or args.map:
            raise UdrlError("--explain, --rules and --map inspect one agent: give --load one file")
        found = [f for p in args.load for f in (sorted(p.rglob("*.zip")) if p.is_dir() else [p])]
        if not found:
            raise UdrlError(f"--load: no agent files (*.zip) in {', '.join(map(str, args.load))}")
        return grade(found, grader, args.out, args.quiet, args.max_agent_mb)
    if args.out is not None:  # a run's result.json there is kept; an older grade is never left beside a refused file
        if stored_result(args.out / "result.json") is not None:
            raise UdrlError(f"--out {args.out} holds a training run (its result.json): give the grade another folder")
        (args.out / "result.json").unlink(missing_ok=True)
    agent, result = evaluate_saved(args.load[0], grader, args.quiet, args.max_agent_mb)
    if args.out is not None:
        write_atomically(args.out / "result.json", json.dumps(result, indent=1) + "\n")
    report_and_inspect(result, agent, args.out, args.explain, args.quiet, args.rules, args.map)
    return 0


if __name__ == "__main__":
    sys.exit(main())
