"""The PEBBLE(+SSL) training loop: explore, pre-train on state entropy, ask for feedback, relabel, SAC.

Read top to bottom: ``Learner.step`` is one environment step and everything scheduled at it. The loop
talks to the outside world only through a teacher (scripted, or a person behind the query protocol)
and a ``MetricsSink``. A person answers late: meanwhile the agent keeps stepping and updating with
the current reward (the state-entropy reward until the first labels arrive).
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from learner.config import RunConfig, schedule_updates
from learner.device import resolve_device
from learner.envs import make_env
from learner.evaluate import Evaluator, eval_seeds
from learner.loop_state import restore, save
from learner.metrics import MetricsSink, NullSink, jsonable, nan_to_none
from learner.person import BackgroundFit, first_ask, next_ask_step, queue_running_dry, take_back_withdrawn
from learner.queries import select_queries
from learner.replay import ReplayBuffer
from learner.reward_model import RewardEnsemble
from learner.sac import SAC
from learner.semi import train_reward, unlabeled_ratio_for
from learner.teachers import (
    QueryTeacher,
    ScriptedTeacher,
    Teacher,
    TeacherConfig,
    as_query_teacher,
    make_teacher,
    segment_margin,
)
from learner.types import PairBatch, concat_pairs
from learner.unsup import StateEntropyReward
from learner.watch import report_fit

METHODS = ("sac", "pebble", "pl", "surf", "cr", "fixmatch", "ns", "strapper", "strapper-paper")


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

    def __init__(self, cfg: RunConfig, teacher: Teacher | QueryTeacher | None = None,
                 sink: MetricsSink | None = None, checkpoint_dir: str | Path | None = None):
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
            raise MemoryError(f"replay buffer needs {need / 2**30:.1f} GiB for {capacity} steps but only "
                              f"{avail / 2**30:.1f} GiB is available; lower loop.steps or loop.replay_capacity")
        self.buffer = ReplayBuffer(capacity, self.env.obs_dim, self.env.act_dim, self.env.state_dim)
        device = resolve_device(lc.device)
        self.agent = SAC(self.env.obs_dim, self.env.act_dim, cfg.sac, seed=lc.seed, device=device)
        self.uses_feedback = lc.method != "sac"
        self.reward_model = (RewardEnsemble(self.env.obs_dim, self.env.act_dim, cfg.reward, seed=lc.seed,
                                            device=device) if self.uses_feedback else None)  # fmt: skip
        self.teacher = as_query_teacher(teacher if teacher is not None else make_teacher(lc.teacher, lc.seed))
        self.oracle = ScriptedTeacher(TeacherConfig(), seed=lc.seed + 1)  # held-out accuracy only
        self.sink = sink or NullSink()
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        self.entropy_reward = StateEntropyReward(k=lc.unsup_k)
        self.labeled: PairBatch | None = None
        self.labels = np.zeros(0, np.float32)
        self.labeled_ids: list[str] = []  # the query id of each labeled row (withdrawals name them)
        self.labels_withdrawn = 0  # answers taken back after delivery (their annotator was excluded)
        self.pending: dict[str, PairBatch] = {}  # query id -> the one pair asked, until answered
        self.step_count = 0  # this and the counters below: all part of a checkpoint
        self.episode = 0
        self.episode_return = 0.0
        self.episode_success = False
        self.labels_asked = 0  # queries posted; the budget caps this
        self.labels_used = 0  # answers received (skips included, as B-Pref counts them)
        self.sessions = 0
        self.fits = 0
        self.unfitted = 0  # answers not yet used by a fit
        self.recent_returns: list[float] = []  # last 10 episodes: B-Pref scales skip/equal thresholds by them
        self.last_accuracy = math.nan
        self.last_eval_step = -1  # env step of the newest evaluation (checkpointed: no repeat on resume)
        self.evaluator: Evaluator | None = None  # built at the first evaluation
        if lc.eval_every:  # a bad eval_episodes fails here, not at the first evaluation
            eval_seeds(lc.seed, lc.eval_episodes)
        self.obs = self.env.reset(seed=lc.seed)
        self.timings = {"update": 0.0, "feedback": 0.0, "env": 0.0}
        self._fit_job: BackgroundFit | None = None  # fit_in_background: the fit running now

    # ----- phases -----

    @property
    def learning_starts(self) -> int:
        """First step of learning on the learned reward (after random exploration and pre-training)."""
        lc = self.cfg.loop
        return lc.seed_steps + (lc.unsup_steps if self.uses_feedback else 0)

    @property
    def first_ask(self) -> int:
        """The env step of the first session (``person.first_ask``)."""
        return first_ask(self)

    @property
    def outstanding(self) -> int:
        """Queries asked but not answered yet."""
        return len(self.pending)

    @property
    def next_ask_step(self) -> int | None:
        """When the next session's queries will be posted (``person.next_ask_step``)."""
        return next_ask_step(self)

    def _act(self) -> np.ndarray:
        if self.step_count < self.cfg.loop.seed_steps:
            return self.rng.uniform(-1.0, 1.0, self.env.act_dim).astype(np.float32)
        return self.agent.act(self.obs)

    def _update(self) -> dict[str, float]:
        batch = self.buffer.sample(self.cfg.sac.batch_size, self.rng)
        if self.uses_feedback and self.fits == 0:
            # Pre-training (and waiting for the first labels): k-NN state entropy among stored states.
            r = self.entropy_reward(batch.obs, self.buffer.obs[: self.buffer.size])  # B-Pref: of obs
            batch = batch._replace(rewards=r)
        return self.agent.update(batch)

    def ask(self) -> int:
        """Post one session's queries (uniform the first time, then ``query_scheme``); returns how many."""
        lc = self.cfg.loop
        assert self.reward_model is not None
        n = min(lc.queries_per_session, lc.budget - self.labels_asked)
        pool = self.buffer.sample_pairs(n * lc.large_batch, self.seg_len, self.rng, lc.query_recent_episodes)
        scheme = "uniform" if self.sessions == 0 else lc.query_scheme
        # As SURF: candidates (with their margins) are ranked whole; the teacher sees the centre H.
        queries = pool.take(select_queries(scheme, pool, n, self.reward_model, self.rng))
        set_margin = getattr(getattr(self.teacher, "teacher", self.teacher), "set_margin", None)
        if set_margin is not None and self.recent_returns:
            set_margin(segment_margin(np.array(self.recent_returns), self.env.episode_length, lc.segment_length))
        ids = self.teacher.submit(queries.window(lc.crop_margin))
        for i, qid in enumerate(ids):
            self.pending[qid] = queries.take(np.array([i]))
        self.labels_asked += n
        self.sessions += 1
        return n

    def collect(self) -> int:
        """Move arrived answers into the labeled set; returns how many arrived."""
        answers = self.teacher.poll()
        if not answers:
            return 0
        unknown = [qid for qid, _ in answers if qid not in self.pending]
        if unknown:  # posted by a run that crashed before checkpointing them: the teacher still has them
            fetched = self._with_margins(self.teacher.fetch(unknown))
            self.labels_asked += len(unknown)  # they were asked all the same: they count to the budget
            for i, qid in enumerate(unknown):
                self.pending[qid] = fetched.take(np.array([i]))
        pairs = concat_pairs([self.pending.pop(qid) for qid, _ in answers])
        y = np.array([v for _, v in answers], np.float32)
        self.labeled = pairs if self.labeled is None else concat_pairs([self.labeled, pairs])
        self.labels = np.concatenate([self.labels, y])
        self.labeled_ids += [qid for qid, _ in answers]
        self.labels_used += len(y)
        self.unfitted += len(y)
        return len(y)

    @property
    def seg_len(self) -> int:
        """Steps of a stored query or unlabeled segment: H plus a margin on each side."""
        return self.cfg.loop.segment_length + 2 * self.cfg.loop.crop_margin

    def _with_margins(self, pairs: PairBatch) -> PairBatch:
        """Pairs a teacher hands back (its H-step view) re-cut from the buffer with their margins."""
        m = self.cfg.loop.crop_margin
        if m == 0 or pairs.left.obs.shape[1] == self.seg_len:
            return pairs
        sides = [self.buffer.segments(seg.starts - m, self.seg_len) for seg in (pairs.left, pairs.right)]
        return PairBatch(*sides)

    def _fit_args(self) -> tuple:
        """``train_reward``'s arguments after the model: the labels so far, unlabeled pairs drawn now."""
        lc = self.cfg.loop
        assert self.reward_model is not None and self.labeled is not None
        unlabeled = None
        if lc.method != "pebble":
            n_u = unlabeled_ratio_for(lc.budget, self.cfg.semi) * len(self.labels)
            unlabeled = self.buffer.sample_pairs(n_u, self.seg_len, self.rng, lc.query_recent_episodes)
        n_labels = int((~np.isnan(self.labels)).sum())
        return (self.labeled, self.labels.copy(), unlabeled, self.cfg.semi), \
            {"margin": lc.crop_margin, "updates": schedule_updates(n_labels, self.cfg.reward),
             "fresh_teacher": lc.fresh_teacher and self.fits > 0}

    def train_reward(self) -> dict:
        """Fit the reward ensemble on the labels so far with the configured method, then relabel."""
        args, kwargs = self._fit_args()
        fit = train_reward(self.cfg.loop.method, self.reward_model, *args, self.rng, **kwargs)
        return self._fitted(fit, self.unfitted, len(args[1]), args[2])

    def _fitted(self, fit: dict, n_answers: int, n_labels: int, unlabeled: PairBatch | None = None) -> dict:
        """After a fit on ``n_labels`` answers (and ``unlabeled`` pairs): relabel the buffer, measure held-out
        accuracy, count, tell a watching sink (``learner.watch``); the feedback record's info."""
        self.buffer.relabel(self.reward_model.predict)
        held = self.buffer.sample_pairs(self.cfg.loop.eval_pairs, self.cfg.loop.segment_length, self.rng)
        self.last_accuracy = self.reward_model.accuracy(held, self.oracle.label(held))
        self.fits += 1
        report_fit(self, fit, unlabeled)
        self.unfitted = max(0, self.unfitted - n_answers)
        return {**fit, "reward_accuracy": self.last_accuracy, "labels_used": n_labels,
                "labels_withdrawn": self.labels_withdrawn}

    def _start_or_finish_background_fit(self, due: bool) -> dict | None:
        """``fit_in_background``: start a fit when one is ``due`` and none runs; the info once one is done."""
        job = self._fit_job
        if job is not None and job.done:
            self._fit_job = None
            self.reward_model = job.model
            return self._fitted(job.result(), job.n_answers, job.n_labels, job.unlabeled)
        if due and job is None:
            args, kwargs = self._fit_args()
            seed = int(self.rng.integers(2**31))  # its own RNG: the loop's stays on this thread
            self._fit_job = BackgroundFit(self.reward_model, self.unfitted, self.cfg.loop.method, *args,
                                          np.random.default_rng(seed), **kwargs)  # fmt: skip
            self._fit_job.n_labels, self._fit_job.unlabeled = len(args[1]), args[2]
        return None

    def _feedback(self) -> None:
        lc = self.cfg.loop
        s = self.step_count
        at_session = s >= self.learning_starts and (s - self.learning_starts) % lc.feedback_every == 0
        pretraining = s < self.learning_starts
        early_first = pretraining and self.sessions == 0 and s >= self.first_ask
        asked_for = (at_session and not self.pending) or (not pretraining and queue_running_dry(self, s))
        if self.labels_asked < lc.budget and (early_first or asked_for):
            self.ask()
            self.sink.write({"event": "waiting", "env_step": s, "outstanding": self.outstanding})
        if self.labeled is not None and (at_session or s % lc.poll_every == 0):
            take_back_withdrawn(self)
        if self.pending and (at_session or s % lc.poll_every == 0):
            if self.collect() and self.pending:
                self.sink.write({"event": "waiting", "env_step": s, "outstanding": self.outstanding})
        # Refit once a session is fully answered (or a session's worth of answers is in, when sessions
        # overlap because they were asked early), or at a session point with some answers waiting.
        full = not self.pending or self.unfitted >= lc.queries_per_session
        # answers to a session asked during pre-training wait for its end (pre-training keeps its length)
        due = bool(self.unfitted and self.labeled is not None and (full or at_session)) and not pretraining
        first = self.fits == 0
        if lc.fit_in_background:
            info = self._start_or_finish_background_fit(due)
        else:
            info = self.train_reward() if due else None
        if info is not None:
            self.sink.write({"event": "feedback", "env_step": s, **jsonable(info)})
            if first:
                self._after_first_fit()

    def _after_first_fit(self) -> None:
        """PEBBLE: forget the entropy-trained critic, then catch up on the learned reward."""
        self.agent.reset_critic()
        for _ in range(self.cfg.loop.reset_update):
            self._update()

    def finish_background_fit(self) -> None:
        """Wait for a running background fit and apply it (the end of a run; tests)."""
        if self._fit_job is not None:
            self._fit_job.result(wait=True)
            first = self.fits == 0
            info = self._start_or_finish_background_fit(due=False)
            if info is not None:
                self.sink.write({"event": "feedback", "env_step": self.step_count, **jsonable(info)})
                if first:
                    self._after_first_fit()

    # ----- the loop -----

    def step(self) -> None:
        """One env step, with whatever learning is scheduled at it."""
        lc = self.cfg.loop
        t0 = time.perf_counter()
        if self.uses_feedback:
            self._feedback()
        t1 = time.perf_counter()
        if self.step_count >= lc.seed_steps:
            self._update()
        t2 = time.perf_counter()

        action = self._act()
        state = self.env.physics_state()
        res = self.env.step(action)
        if self.reward_model is None:
            r_hat = res.reward  # plain SAC learns from the true reward
        elif self.fits:
            r_hat = float(self.reward_model.predict(self.obs[None], action[None])[0])
        else:
            r_hat = 0.0  # relabeled at the first fit; until then SAC uses the intrinsic reward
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
                "labels_used": self.labels_used, "reward_accuracy": nan_to_none(self.last_accuracy),
            })
            self.recent_returns = [*self.recent_returns[-9:], self.episode_return]
            self.episode += 1
            self.episode_return, self.episode_success = 0.0, False
            self.obs = self.env.reset()
        t3 = time.perf_counter()
        self.timings["feedback"] += t1 - t0
        self.timings["update"] += t2 - t1
        self.timings["env"] += t3 - t2
        if lc.eval_every and self.step_count % lc.eval_every == 0:
            self.evaluate()

    def evaluate(self) -> dict:
        """Score the policy's mean action on the evaluation episodes (learner.evaluate), reading the actor
        only: training goes on exactly as without it. Writes and returns the ``eval`` record."""
        t0, lc = time.perf_counter(), self.cfg.loop
        self.evaluator = self.evaluator or Evaluator(lc.env, lc.seed, lc.eval_episodes)
        record = {"event": "eval", "env_step": self.step_count, "labels_used": self.labels_used,
                  **self.evaluator.run(lambda obs: self.agent.act(obs, deterministic=True))}  # fmt: skip
        self.sink.write(record)
        self.last_eval_step = self.step_count
        self.timings["eval"] = self.timings.get("eval", 0.0) + time.perf_counter() - t0  # .get: old checkpoints
        return record

    def run(self, steps: int | None = None, progress: Callable[[int], None] | None = None,
            should_stop: Callable[[], bool] | None = None) -> None:
        """Step until ``steps`` (default: the config's) env steps in total, or until ``should_stop()``.

        With a checkpoint folder, saves every ``checkpoint_every`` steps and once more on the way out.
        """
        end = self.cfg.loop.steps if steps is None else steps
        every = self.cfg.loop.checkpoint_every
        while self.step_count < end:
            if should_stop is not None and should_stop():
                break
            self.step()
            if progress is not None:
                progress(1)
            if self.checkpoint_dir is not None and every and self.step_count % every == 0:
                self.save_checkpoint()
        if self.step_count >= self.cfg.loop.steps:
            self.finish_background_fit()  # the run is over: its last answers still reach the model
            if self.cfg.loop.eval_every and self.last_eval_step != self.step_count:
                self.evaluate()  # the final evaluation, unless the last step had one
        if self.checkpoint_dir is not None:
            self.save_checkpoint()

    # ----- checkpoints (the (de)serialisation lives in learner/loop_state.py) -----

    def save_checkpoint(self) -> Path:
        """Write a checkpoint of everything needed to resume; returns its folder."""
        assert self.checkpoint_dir is not None, "this learner has no checkpoint folder"
        return save(self, self.checkpoint_dir)

    @classmethod
    def resume(cls, cfg: RunConfig, checkpoint_dir: str | Path, teacher: Teacher | QueryTeacher | None = None,
               sink: MetricsSink | None = None) -> Learner:
        """A learner restored from the newest complete checkpoint in the folder, else a fresh one."""
        from learner.checkpoint import latest_checkpoint

        learner = cls(cfg, teacher=teacher, sink=sink, checkpoint_dir=checkpoint_dir)
        path = latest_checkpoint(checkpoint_dir)
        if path is not None:
            restore(learner, path)
        return learner
