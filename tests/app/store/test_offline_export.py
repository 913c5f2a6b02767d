"""app/store/offline_export.py: `preflab export --format preference-transformer` writes the pref_dataset dict that
Preference Transformer's training loop batches and feeds its reward model, with the filters applied."""

from __future__ import annotations

from datetime import timedelta

import numpy as np
from click.testing import CliRunner
from sqlmodel import Session

from app.cli import cli
from app.store.models import Label, Pair
from app.store.payload import decode_payload
from tests.app.conftest import account_id


def index_batch(batch, indices):
    """Preference Transformer's JaxPref/replay_buffer.index_batch, as its training loop calls it."""
    return {key: batch[key][indices, ...] for key in batch}


def bt_loss(batch, w: np.ndarray) -> float:
    """The loss MR.train computes (softmax cross-entropy of the two segments' summed rewards against labels),
    for a linear reward r(s, a) = [s, a] @ w, reading the keys its loss function reads."""
    obs_1, act_1, obs_2, act_2 = batch["observations"], batch["actions"], batch["observations_2"], batch["actions_2"]
    labels, (b, t, _) = batch["labels"], batch["observations"].shape
    assert batch["timestep_1"].shape == batch["timestep_2"].shape == (b, t)
    r1 = (np.concatenate([obs_1, act_1], -1) @ w).reshape(b, t).sum(1)
    r2 = (np.concatenate([obs_2, act_2], -1) @ w).reshape(b, t).sum(1)
    logits = np.stack([r1, r2], 1)
    logp = logits - np.logaddexp(logits[:, :1], logits[:, 1:])
    return float(-(labels * logp).sum(1).mean())


def test_preference_transformer_export_loads_and_trains_as_that_code_does(app, engine, add_pairs, make_user, clock,
                                                                          tmp_path):  # fmt: skip
    ids = add_pairs(5, k=2)
    for name in ("ann", "bob", "eve"):
        make_user(name)
    ann, bob, eve = (account_id(app, n) for n in ("ann", "bob", "eve"))
    early = clock.now - timedelta(hours=1)
    answers = [(ids[0], ann, "left"), (ids[0], bob, "left"),  # both: left
               (ids[1], ann, "left"), (ids[1], bob, "right"),  # a tie
               (ids[2], ann, "skip"), (ids[2], bob, "right"),  # the skip is not a vote
               (ids[3], eve, "left"),  # eve's answer was set aside (she was excluded)
               (ids[4], ann, "equal")]  # fmt: skip
    with Session(engine) as s:
        original = s.get(Pair, ids[0])
        s.add(Pair(id="run1-zgold", run_id="run1", env="walker_walk", segment_length=original.segment_length,
                   payload=original.payload, gold_answer="left", gold_of=ids[0], labels_wanted=0))  # fmt: skip
        s.flush()
        answers.append(("run1-zgold", ann, "right"))  # a gold pair: measures ann, no data unless --gold
        for pid, who, choice in answers:
            s.add(Label(pair_id=pid, annotator_id=who, choice=choice, excluded=who == eve,
                        created_at=early if pid == ids[4] else clock.now))  # fmt: skip
        s.commit()
        pairs = {p: decode_payload(s.get(Pair, p).payload) for p in ids}
    out = tmp_path / "pt.npz"
    r = CliRunner().invoke(cli, ["export", "--db", str(engine.url), "--out", str(out), "--format",
                                 "preference-transformer", "--run", "run1"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "wrote 4 pairs (preference-transformer)" in r.stdout
    with np.load(out, allow_pickle=False) as npz:  # no pickle: a dict of arrays, as PT's loaders return
        pref_dataset = dict(npz)
    want = [ids[0], ids[1], ids[2], ids[4]]  # rows by pair id; the excluded-only pair is not there
    assert pref_dataset["labels"].tolist() == [[1, 0], [0.5, 0.5], [0, 1], [0.5, 0.5]]
    assert pref_dataset["votes"].tolist() == [[2, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1]]
    for i, pid in enumerate(want):
        assert np.array_equal(pref_dataset["observations"][i], pairs[pid]["left_obs"])
        assert np.array_equal(pref_dataset["actions_2"][i], pairs[pid]["right_actions"])
        sums = pairs[pid]["left_true_rewards"].sum(), pairs[pid]["right_true_rewards"].sum()
        assert pref_dataset["script_labels"][i].tolist() == ([0.0, 1.0] if sums[0] < sums[1] else [1.0, 0.0])
    assert pref_dataset["timestep_1"][0].tolist() == list(range(1, pref_dataset["observations"].shape[1] + 1))
    # PT's training loop: shuffle, cut batches with index_batch, hand each to the reward model's loss.
    data_size = pref_dataset["observations"].shape[0]
    batch_size = 3
    interval = int(data_size / batch_size) + 1
    rng = np.random.default_rng(0)
    shuffled_idx = rng.permutation(data_size)
    dim = pref_dataset["observations"].shape[2] + pref_dataset["actions"].shape[2]
    losses = [bt_loss(index_batch(pref_dataset, shuffled_idx[i * batch_size:(i + 1) * batch_size]), np.zeros(dim))
              for i in range(interval) if i * batch_size < data_size]  # fmt: skip
    assert np.allclose(losses, np.log(2))  # a zero reward: P = 1/2 for every pair, finite everywhere

    since = (clock.now - timedelta(minutes=1)).strftime("%Y-%m-%dT%H:%M:%S")
    r = CliRunner().invoke(cli, ["export", "--db", str(engine.url), "--out", str(out), "--format",
                                 "preference-transformer", "--since", since, "--excluded", "--gold"])  # fmt: skip
    assert r.exit_code == 0, r.output
    with np.load(out, allow_pickle=False) as npz:  # eve's answer and the gold pair in, the early answer out
        assert npz["votes"].tolist() == [[2, 0, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0]]
    bad = CliRunner().invoke(cli, ["export", "--db", str(engine.url), "--out", str(tmp_path / "x.jsonl"),
                                   "--excluded"])  # fmt: skip
    assert bad.exit_code == 1 and "filter --format preference-transformer" in bad.stderr
    assert not (tmp_path / "x.jsonl").exists()
