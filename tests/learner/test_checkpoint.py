"""Checkpoints and resume; a teacher that answers late (a person) and one that loses track."""

import math

import numpy as np

from learner.checkpoint import latest_checkpoint, list_checkpoints
from learner.loop import Learner
from learner.metrics import ListSink
from learner.teachers import ScriptedTeacher, TeacherConfig
from tests.learner.test_loop import tiny


class LateTeacher:
    """Answers each query ``delay`` polls after it was posted; keeps every query it was given."""

    def __init__(self, delay: int):
        self.delay, self.oracle = delay, ScriptedTeacher(TeacherConfig(), seed=0)
        self.waiting: list[tuple[int, str, float]] = []
        self.store, self.polls, self.next = {}, 0, 0

    def submit(self, pairs):
        ids = [f"h{self.next + i}" for i in range(len(pairs))]
        self.next += len(pairs)
        for i, (qid, y) in enumerate(zip(ids, self.oracle.label(pairs))):
            self.waiting.append((self.polls + self.delay, qid, float(y)))
            self.store[qid] = pairs.take(np.array([i]))
        return ids

    def poll(self):
        self.polls += 1
        due = [(q, y) for t, q, y in self.waiting if t <= self.polls]
        self.waiting = [w for w in self.waiting if w[0] > self.polls]
        return due

    def fetch(self, ids):
        from learner.types import concat_pairs
        return concat_pairs([self.store[q] for q in ids])

    def state_dict(self):
        return {"polls": self.polls}

    def load_state_dict(self, state):
        self.polls = state["polls"]


def test_the_agent_keeps_learning_while_labels_are_outstanding():
    sink = ListSink()
    learner = Learner(tiny("poll_every=10", "steps=400"), teacher=LateTeacher(delay=5), sink=sink)
    learner.run()
    waiting = [r for r in sink.records if r["event"] == "waiting"]
    fits = [r for r in sink.records if r["event"] == "feedback"]
    assert waiting[0] == {"event": "waiting", "env_step": 200, "outstanding": 10}
    # Asked at step 200, polled every 10 steps, answered on the 5th poll: fit at step 240.
    assert fits[0]["env_step"] == 240 and fits[0]["labels_used"] == 10
    assert learner.agent.updates > 300  # SAC never paused while waiting


def test_checkpoint_resume_keeps_counters_labels_and_buffer(tmp_path):
    cfg = tiny("steps=600", "checkpoint_every=250")
    a = Learner(cfg, checkpoint_dir=tmp_path)
    a.run(520)
    saved = latest_checkpoint(tmp_path)
    assert saved is not None and saved.name.endswith("000000000520")
    assert [p.name[-3:] for p in list_checkpoints(tmp_path)] == ["250", "500", "520"]
    b = Learner.resume(cfg, tmp_path)
    assert (b.step_count, b.labels_used, b.labels_asked, b.sessions, b.fits) == \
        (a.step_count, a.labels_used, a.labels_asked, a.sessions, a.fits)
    np.testing.assert_array_equal(b.labels, a.labels)
    assert b.labeled_ids == a.labeled_ids and len(b.labeled_ids) == len(b.labels) > 0
    np.testing.assert_array_equal(b.labeled.left.obs, a.labeled.left.obs)
    np.testing.assert_array_equal(b.buffer.rewards[:520], a.buffer.rewards[:520])
    for k, v in a.agent.actor.state_dict().items():
        assert np.array_equal(v.numpy(), b.agent.actor.state_dict()[k].numpy())
    assert b.rng.bit_generator.state == a.rng.bit_generator.state
    b.run()  # and it carries on to the end
    assert b.step_count == 600 and b.labels_used == 25


def test_a_save_killed_midway_leaves_the_previous_checkpoint(tmp_path):
    cfg = tiny("steps=300")
    a = Learner(cfg, checkpoint_dir=tmp_path)
    a.run(250)
    good = latest_checkpoint(tmp_path)
    # What a kill -9 during the next save leaves behind: a half-written temporary folder.
    broken = tmp_path / ".tmp-ckpt-000000000300-999"
    broken.mkdir()
    (broken / "nets.pt").write_bytes(b"\x80partial")
    assert latest_checkpoint(tmp_path) == good
    assert Learner.resume(cfg, tmp_path).step_count == 250


def test_resume_uses_answers_to_queries_it_never_checkpointed(tmp_path):
    cfg = tiny("poll_every=10", "steps=400")
    teacher = LateTeacher(delay=3)
    a = Learner(cfg, teacher=teacher, checkpoint_dir=tmp_path)
    a.run(150)  # checkpoint before the first session...
    while a.step_count < 210:  # ...then the session is posted at 200 and the learner dies unsaved
        a.step()
    assert a.outstanding == 10 and a.labels_used == 0
    b = Learner.resume(cfg, tmp_path, teacher=teacher)
    assert b.step_count == 150 and not b.pending
    b.run(400)
    # The answers to the lost session came in and were fetched; every posted query is counted once.
    assert teacher.next == b.labels_asked
    answered = teacher.next - len(teacher.waiting)
    assert b.labels_used == answered and len(b.labels) == answered and answered >= 20
    assert math.isfinite(b.last_accuracy)


CHILD = """
import sys
from learner.loop import Learner
from tests.learner.test_loop import tiny
learner = Learner(tiny("steps=400"), checkpoint_dir=sys.argv[1])
learner.run(250)
print("saving", flush=True)
while True:  # save over and over until killed, so the kill lands inside a save sooner or later
    learner.step()
    learner.save_checkpoint()
"""


def test_kill_9_during_saves_leaves_a_loadable_checkpoint(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from learner.checkpoint import read_checkpoint

    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    with subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, env=env,
                          text=True) as child:
        assert child.stdout.readline().strip() == "saving"
        time.sleep(2.0)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    path = latest_checkpoint(tmp_path)
    assert path is not None
    nets, arrays, state = read_checkpoint(path)  # every file of it is complete
    assert state["step_count"] >= 250 and arrays["labels"].shape == (state["labels_used"],)
    resumed = Learner.resume(tiny("steps=400"), tmp_path)
    assert resumed.step_count == state["step_count"] and resumed.labels_used == state["labels_used"]


class PersonTeacher(LateTeacher):
    """A LateTeacher that, like the app's queue, says how many queries nobody has answered yet."""

    def unanswered(self):
        return len(self.waiting)



def test_ask_early_posts_the_next_session_when_the_queue_runs_dry():
    runs = {}
    for early in (False, True):
        sink = ListSink()
        learner = Learner(tiny("poll_every=10", "steps=520", f"ask_early={early}"),
                          teacher=PersonTeacher(delay=5), sink=sink)
        steps_seen = []
        while learner.step_count < 520:
            steps_seen.append((learner.step_count, learner.next_ask_step))
            learner.step()
        runs[early] = (sink, learner, dict(steps_seen))
    (_, late, late_next), (_, early, early_next) = runs[False], runs[True]
    fits = {k: [r["env_step"] for r in s.records if r["event"] == "feedback"] for k, (s, _, _) in runs.items()}
    # Old schedule: sessions at 200 and 350 (feedback_every 150), each answered 5 polls later.
    assert fits[False] == [240, 390]
    # Early: the 10 answers arrive at 240; at the next poll (250) nobody holds a query -> session 2 at
    # 250, answered 5 polls later (its first poll is at 250 itself) at 290; session 3 (the last 5 of 25)
    # at 300, answered at 340.
    assert fits[True] == [240, 290, 340]
    assert early.labels_used == 25 and late.labels_used == 20
    # What the page is told: the next session point under each schedule.
    assert late_next[100] == 200 and late_next[241] == 350 and early_next[241] == 250
    assert early_next[400] is None  # budget spent


def test_first_ask_step_poses_the_first_session_during_pretraining_and_fits_it_after():
    """Issue 29: people get pairs after the random steps; pre-training still runs its full length."""
    sink = ListSink()
    cfg = tiny("poll_every=10", "steps=400", "ask_early=true", "first_ask_step=100", "segment_length=5")
    learner = Learner(cfg, teacher=PersonTeacher(delay=2), sink=sink)
    asks = {}
    while learner.step_count < 400:
        asks[learner.step_count] = (learner.next_ask_step, learner.sessions, learner.fits)
        learner.step()
    waiting = [r["env_step"] for r in sink.records if r["event"] == "waiting"]
    fits = [r["env_step"] for r in sink.records if r["event"] == "feedback"]
    assert asks[50] == (100, 0, 0)  # what the page is told while the random steps run
    assert waiting[0] == 100 and asks[101][1] == 1  # the first session, from the first 100 steps
    # answered two polls later (step ~120), but pre-training (to step 200) runs on: one session, no fit
    assert asks[199] == (200, 1, 0)
    assert fits[0] == 200 and learner.fits >= 2
    assert learner.buffer.size == 400


def test_first_ask_step_waits_for_a_segment_per_query():
    cfg = tiny("ask_early=true", "first_ask_step=20", "segment_length=5")  # 10 queries x 2 x 5 steps
    assert Learner(cfg, teacher=PersonTeacher(delay=2), sink=ListSink()).first_ask == 100
    assert Learner(tiny(), teacher=PersonTeacher(delay=2), sink=ListSink()).first_ask == 200  # off: as before


def test_ask_early_is_never_used_with_a_teacher_that_answers_itself():
    sink = ListSink()
    learner = Learner(tiny("ask_early=true"), sink=sink)  # the scripted oracle, answered at submit
    learner.run()
    assert [r["env_step"] for r in sink.records if r["event"] == "feedback"] == [200, 350, 500]


class WithdrawingTeacher(LateTeacher):
    """A LateTeacher that takes back two delivered answers once, then answers them again later."""

    def __init__(self, delay):
        super().__init__(delay)
        self.take_back: list[str] = []

    def withdrawn(self):
        out, self.take_back = self.take_back, []
        for qid in out:  # someone else answers the reopened pair a few polls later
            self.waiting.append((self.polls + self.delay, qid, 0.0))
        return out


def test_30_withdrawn_answers_leave_the_labeled_set_and_wait_for_a_new_answer():
    sink = ListSink()
    teacher = WithdrawingTeacher(delay=2)
    learner = Learner(tiny("poll_every=10", "steps=400"), teacher=teacher, sink=sink)
    learner.run(230)  # session 1 asked at 200, answered at 210, fitted
    assert learner.labels_used == 10 and learner.labeled_ids == [f"h{i}" for i in range(10)]
    before = dict(zip(learner.labeled_ids, learner.labels))
    teacher.take_back = ["h3", "h7"]
    learner.run(231)  # the poll at step 230 hears of it
    assert learner.labels_withdrawn == 2 and "h3" in learner.pending and "h7" in learner.pending
    withdrawn = [r for r in sink.records if r["event"] == "withdrawn"]
    assert withdrawn == [{"event": "withdrawn", "env_step": 230, "withdrawn": 2, "labels_withdrawn": 2,
                          "labels_used": 8, "outstanding": 2}]  # fmt: skip
    assert len(learner.labels) == 8 and "h3" not in learner.labeled_ids
    learner.run(300)  # the new answers (y = 0) arrive and replace the old ones
    after = dict(zip(learner.labeled_ids, learner.labels))
    assert learner.labels_used == 10 and (after["h3"], after["h7"]) == (0.0, 0.0)
    assert all(after[q] == before[q] for q in before if q not in ("h3", "h7"))
    fits = [r for r in sink.records if r["event"] == "feedback"]
    assert fits[-1]["labels_withdrawn"] == 2 and fits[-1]["env_step"] == 240  # refitted with the new answers


def test_a_background_fit_lets_the_agent_keep_stepping_and_lands_when_done():
    sink = ListSink()
    learner = Learner(tiny("poll_every=10", "steps=400", "fit_in_background=true"), teacher=LateTeacher(delay=2),
                      sink=sink)  # fmt: skip
    old = learner.reward_model
    learner.run(211)  # session 1 asked at 200, answered at 210: the fit starts there, in a thread
    assert learner.fits == 0 or learner._fit_job is None  # running, or already landed (tiny nets are quick)
    learner.finish_background_fit()
    assert learner.fits == 1 and learner.unfitted == 0 and learner.reward_model is not old  # the copy won
    fits = [r for r in sink.records if r["event"] == "feedback"]
    assert len(fits) == 1 and fits[0]["labels_used"] == 10 and fits[0]["env_step"] >= 210
    n = learner.step_count
    r = learner.reward_model.predict(learner.buffer.obs[:n], learner.buffer.actions[:n])
    np.testing.assert_allclose(learner.buffer.rewards[:n], r, rtol=1e-5, atol=1e-6)  # relabeled with it
    learner.run()
    assert learner.labels_used == 20 and learner.fits == 2 and learner._fit_job is None  # the last one landed
