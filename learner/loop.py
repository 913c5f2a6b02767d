"""The PEBBLE(+SSL) training loop: explore, pre-train on state entropy, ask for feedback, relabel, SAC.

Read top to bottom: ``Learner.step`` is one environment step and everything scheduled at it. The loop
talks to the outside world only through a ``Teacher`` (labels pairs) and a ``MetricsSink``.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable

import numpy as np
import torch

from learner.config import RunConfig
from learner.envs import make_env
from learner.metrics import MetricsSink, NullSink
from learner.queries import select_queries
from learner.replay import ReplayBuffer
from learner.reward_model import RewardEnsemble
from learner.sac import SAC
from learner.teachers import ScriptedTeacher, Teacher, TeacherConfig, make_teacher, segment_margin
from learner.types import PairBatch, concat_pairs
from learner.unsup import StateEntropyReward

METHODS = ("sac", "pebble", "pl", "surf", "cr", "fixmatch", "ns", "strapper")


def seed_everything(seed: int) -> None:
    """Seed Python, numpy's legacy global and torch; components still get their own generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def memory_available() -> int | None:
    """Bytes the OS reports as available (Linux /proc/meminfo), or None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


class Learner:
    """One run: env, replay buffer, SAC agent, reward ensemble, teacher, counters."""

    def __init__(self, cfg: RunConfig, teacher: Teacher | None = None, sink: MetricsSink | None = None):
        lc = cfg.loop
        if lc.method not in METHODS:
            raise ValueError(f"unknown method {lc.method!r}; choose one of {', '.join(METHODS)}")
        self.cfg = cfg
        if lc.threads:
            torch.set_num_threads(lc.threads)
        seed_everything(lc.seed)
        self.rng = np.random.default_rng(lc.seed)
        self.env = make_env(lc.env, seed=lc.seed)
        capacity = lc.replay_capacity or lc.steps
        need = ReplayBuffer.nbytes_for(capacity, self.env.obs_dim, self.env.act_dim, self.env.state_dim)
        avail = memory_available()
        if avail is not None and need > 0.8 * avail:
            raise MemoryError(
                f"replay buffer needs {need / 2**30:.1f} GiB for {capacity} steps but only "
                f"{avail / 2**30:.1f} GiB is available; lower loop.steps or loop.replay_capacity"
            )
        self.buffer = ReplayBuffer(capacity, self.env.obs_dim, self.env.act_dim, self.env.state_dim)
        self.agent = SAC(self.env.obs_dim, self.env.act_dim, cfg.sac, seed=lc.seed)
        self.uses_feedback = lc.method != "sac"
        self.reward_model = (
            RewardEnsemble(self.env.obs_dim, self.env.act_dim, cfg.reward, seed=lc.seed)
            if self.uses_feedback else None
        )
        self.teacher = teacher if teacher is not None else make_teacher(lc.teacher, seed=lc.seed)
        self.oracle = ScriptedTeacher(TeacherConfig(), seed=lc.seed + 1)  # held-out accuracy only
        self.sink = sink or NullSink()
        self.entropy_reward = StateEntropyReward(k=lc.unsup_k)
        self.labeled: PairBatch | None = None
        self.labels = np.zeros(0, np.float32)
        # Counters (all part of a checkpoint).
        self.step_count = 0
        self.episode = 0
        self.episode_return = 0.0
        self.episode_success = False
        self.labels_used = 0
        self.sessions = 0
        self.recent_returns: list[float] = []  # last 10 episodes: B-Pref scales skip/equal thresholds by them
        self.last_accuracy = math.nan
        self.obs = self.env.reset(seed=lc.seed)
        self.timings = {"update": 0.0, "feedback": 0.0, "env": 0.0}

    # ----- phases -----

    @property
    def learning_starts(self) -> int:
        """First step of learning on the learned reward (after random exploration and pre-training)."""
        lc = self.cfg.loop
        return lc.seed_steps + (lc.unsup_steps if self.uses_feedback else 0)

    def _act(self) -> np.ndarray:
        if self.step_count < self.cfg.loop.seed_steps:
            return self.rng.uniform(-1.0, 1.0, self.env.act_dim).astype(np.float32)
        return self.agent.act(self.obs)

    def _update(self) -> dict[str, float]:
        batch = self.buffer.sample(self.cfg.sac.batch_size, self.rng)
        if self.step_count < self.learning_starts:
            # Unsupervised pre-training: reward is the k-NN state entropy among stored states.
            r = self.entropy_reward(batch.next_obs, self.buffer.obs[: self.buffer.size])
            batch = batch._replace(rewards=r)
        return self.agent.update(batch)

    def feedback_session(self) -> dict[str, float]:
        """Query the teacher, refit the reward ensemble, relabel the whole buffer."""
        lc = self.cfg.loop
        assert self.reward_model is not None
        n = min(lc.queries_per_session, lc.budget - self.labels_used)
        pool = self.buffer.sample_pairs(n * lc.large_batch, lc.segment_length, self.rng)
        scheme = "uniform" if self.sessions == 0 else lc.query_scheme
        set_margin = getattr(self.teacher, "set_margin", None)
        if set_margin is not None and self.recent_returns:
            set_margin(segment_margin(np.array(self.recent_returns), self.env.episode_length, lc.segment_length))
        queries = pool.take(select_queries(scheme, pool, n, self.reward_model, self.rng))
        y = np.asarray(self.teacher.label(queries), np.float32)
        self.labels_used += len(y)
        self.sessions += 1
        self._add_labels(queries, y)
        fit = self.train_reward()
        self.buffer.relabel(self.reward_model.predict)
        held = self.buffer.sample_pairs(lc.eval_pairs, lc.segment_length, self.rng)
        self.last_accuracy = self.reward_model.accuracy(held, self.oracle.label(held))
        return {**fit, "reward_accuracy": self.last_accuracy, "labels_used": self.labels_used}

    def _add_labels(self, pairs: PairBatch, y: np.ndarray) -> None:
        self.labeled = pairs if self.labeled is None else concat_pairs([self.labeled, pairs])
        self.labels = np.concatenate([self.labels, y])

    def train_reward(self) -> dict[str, float]:
        """Fit the reward ensemble on the labels so far with the configured method."""
        assert self.reward_model is not None and self.labeled is not None
        return self.reward_model.fit(self.labeled, self.labels, self.rng)

    # ----- the loop -----

    def step(self) -> None:
        """One env step, with whatever learning is scheduled at it."""
        lc = self.cfg.loop
        t0 = time.perf_counter()
        s = self.step_count
        if self.uses_feedback and s >= self.learning_starts and self.labels_used < lc.budget and (
            s == self.learning_starts or (s - self.learning_starts) % lc.feedback_every == 0
        ):
            first = self.sessions == 0
            info = self.feedback_session()
            self.sink.write({"event": "feedback", "env_step": s, **info})
            if first:
                # PEBBLE: forget the entropy-trained critic, then catch up on the learned reward.
                self.agent.reset_critic()
                for _ in range(lc.reset_update):
                    self._update()
        t1 = time.perf_counter()
        if s >= lc.seed_steps:
            self._update()
        t2 = time.perf_counter()

        action = self._act()
        state = self.env.physics_state()
        res = self.env.step(action)
        if self.reward_model is None:
            r_hat = res.reward  # plain SAC learns from the true reward
        elif self.sessions:
            r_hat = float(self.reward_model.predict(self.obs[None], action[None])[0])
        else:
            r_hat = 0.0  # pre-training: SAC's reward is the intrinsic one, computed per batch
        self.buffer.add(self.obs, action, r_hat, res.reward, res.obs, res.terminated, res.success, state,
                        self.episode)
        self.episode_return += res.reward
        self.episode_success |= res.success
        self.step_count += 1
        self.obs = res.obs
        if res.terminated or res.truncated:
            self.sink.write({
                "event": "episode", "env_step": self.step_count, "episode": self.episode,
                "episode_return": self.episode_return, "success": float(self.episode_success),
                "labels_used": self.labels_used, "reward_accuracy": self.last_accuracy,
            })
            self.recent_returns = [*self.recent_returns[-9:], self.episode_return]
            self.episode += 1
            self.episode_return, self.episode_success = 0.0, False
            self.obs = self.env.reset()
        t3 = time.perf_counter()
        self.timings["feedback"] += t1 - t0
        self.timings["update"] += t2 - t1
        self.timings["env"] += t3 - t2

    def run(self, steps: int | None = None, progress: Callable[[int], None] | None = None) -> None:
        """Step until ``steps`` (default: the config's) env steps in total have been taken."""
        end = self.cfg.loop.steps if steps is None else steps
        while self.step_count < end:
            self.step()
            if progress is not None:
                progress(1)


