"""Labels excluded after the learner got them (RELIABILITY 30): what the SQL teacher tells the learner.

An excluded annotator's labels are flagged (``app.store.users.set_excluded``), which reopens their pairs.
For a pair whose answer was already delivered, the learner must drop that answer and wait for a new one;
for a pair still collecting its k answers, the excluded one simply stops counting.

An oracle's answer a researcher excludes (``app.store.users.exclude_label``; e.g. a planted flipped label) is
flagged too, but an oracle pair is never asked of people, so no new answer would come: the teacher withdraws
it all the same and owes the learner a skip for it (``SQLTeacher.skips_owed``, in its state dict), which its
next ``poll`` pays (y NaN, ``mean_y`` of no answer), so the learner drops the answer for good and never waits
on the pair. One excluded before it was delivered is delivered as that skip at once.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlmodel import Session

from app.store.models import Label, Pair


def withdrawn_pairs(teacher) -> list[str]:
    """Pairs whose delivered answer included a label that has since been excluded (RELIABILITY 30),
    each once: the learner drops the answer, and the pair (reopened by the exclusion) is answered again
    by someone else; its other labels still stand and wait in ``partial`` for that answer. An oracle pair's
    is answered again by the teacher itself, as a skip at its next poll (``skips_owed``). ``teacher`` is an
    ``SQLTeacher``: its cursor, ``partial``, ``given_up``, ``skips_owed`` and ``withdrawn_labels`` are updated."""
    with Session(teacher.engine) as s:
        rows = s.exec(
            select(Label.id, Label.pair_id, Label.choice, Label.source, Pair.meta)
            .join(Pair, Pair.id == Label.pair_id)
            .where(Pair.run_id == teacher.run_id, Label.id <= teacher.cursor, Label.excluded.is_(True),
                   Label.source.in_(("human", "oracle")), Label.id.not_in(teacher.withdrawn_labels))
            .order_by(Label.id)
        ).all()  # fmt: skip
        out: list[str] = []
        for label_id, pair_id, choice, source, meta in rows:
            if source == "oracle":
                if (meta or {}).get("teacher") != "oracle":
                    continue  # a mixed run's audit of a person's pair: never delivered (nor excludable)
                teacher.withdrawn_labels.add(label_id)
                if pair_id not in out and pair_id not in teacher.skips_owed:
                    out.append(pair_id)
                    teacher.skips_owed.append(pair_id)
                continue
            teacher.withdrawn_labels.add(label_id)
            if pair_id in teacher.partial:  # not delivered yet: that answer simply no longer counts
                if choice in teacher.partial[pair_id]:
                    teacher.partial[pair_id].remove(choice)
                continue
            if pair_id in out or pair_id in teacher.given_up:
                continue
            out.append(pair_id)
            teacher.partial[pair_id] = list(
                s.exec(
                    select(Label.choice).where(
                        Label.pair_id == pair_id, Label.id <= teacher.cursor, Label.excluded.is_(False),
                        Label.source == "human",
                    )
                ).scalars()
            )  # fmt: skip
    return out
