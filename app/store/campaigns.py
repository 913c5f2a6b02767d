"""Campaigns: runs without a learner, whose pairs come from a pairs file (docs/pair-files.md) for people to label.

A campaign is a ``Run`` with ``campaign = True``: the supervisor starts no learner for it, and everything
else (render workers, the queue with redundancy k, side draws, gold, qualification, exclusion, history,
instructions) treats it as any running run. Its import is streaming and all-or-nothing, in two passes over
the file: ``check_file`` here reads every line (``learner.pair_files``: shapes against the env, finite
numbers, every state loaded into the simulator) keeping a digest per pair and any old labels, then
``app.store.campaign_import.import_campaign`` reads it again and writes the run and its new pairs in chunks.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from app.store.models import Pair
from app.store.payload import encode_payload
from app.store.validate import ENV_SPACES, ID_RE, finite_json
from learner.pair_files import EnvTable, PairFileError, PairRecord, read_pair_file

MAX_K = 20
#: What an old label keeps of its line (the export's provenance keys); the label itself is ``label``.
OLD_LABEL_KEYS = ("label", "source", "annotator", "created_at", "response_ms", "swapped", "excluded", "gold_answer")


class CampaignError(ValueError):
    """The campaign was refused; one line (``FILE: line N: why`` for a bad line); nothing was written."""


@dataclass(frozen=True)
class CampaignConfig:
    """How ``preflab campaign new`` sets a campaign up; gold settings left None keep a run's defaults."""

    env: str
    """Env of every pair (learner.envs.ENV_NAMES); a line of another env is refused."""
    k: int = 3
    """Redundancy: labels wanted per pair (the issue's default; a live run asks 1)."""
    run_id: str | None = None
    """The campaign's run id; None: a fresh one. An existing campaign of the same env gets the new pairs."""
    gold_first: int | None = None
    """Qualification: a new annotator's first N pairs are gold (Run.gold_first; 0: none)."""
    gold_pass: int | None = None
    """Right gold answers among those needed before one's labels count (Run.gold_pass)."""
    gold_rate: float | None = None
    """Share of gold pairs afterwards (Run.gold_rate)."""
    gold_margin: float | None = None
    """Automatic gold from the pairs' true rewards needs this relative return gap (Run.gold_margin)."""
    instruction: str | None = None
    """What "better" means, shown to annotators; None: the env's default."""
    start: bool = True
    """Open it to annotators at once (status running); otherwise created, started from the dashboard."""

    def __post_init__(self):
        if self.env not in ENV_SPACES:
            raise CampaignError(f"unknown env {self.env!r}; choose one of {', '.join(ENV_SPACES)}")
        if not 1 <= self.k <= MAX_K:
            raise CampaignError(f"k must be in 1..{MAX_K}, not {self.k}")
        if self.run_id is not None and not ID_RE.match(self.run_id):
            raise CampaignError("a run id is 1-200 characters of letters, digits or _.:-")

    def gold(self) -> dict:
        """The gold settings given (``app.store.runs.GOLD_SETTINGS`` keys)."""
        names = ("gold_first", "gold_pass", "gold_rate", "gold_margin")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


@dataclass
class Checked:
    """What the first pass learned: each pair's first line and digest, and the old labels of labeled lines."""

    path: Path
    first: dict[str, tuple[int, bytes]] = field(default_factory=dict)
    old_labels: dict[str, list[dict]] = field(default_factory=dict)
    lines: int = 0


@dataclass(frozen=True)
class CampaignResult:
    """What an import did."""

    run_id: str
    created: bool  # the run is new
    pairs_added: int
    pairs_present: int  # pairs of the file the campaign had already
    lines: int


def digest(rec: PairRecord) -> bytes:
    """What two lines of one pair must agree on: env, length, and both sides' arrays and scenes."""
    h = hashlib.sha256(f"{rec.env}|{rec.segment_length}".encode())
    for side in (rec.left, rec.right):
        for arr in (side.observations, side.actions, side.true_rewards, side.states):
            h.update(b"-" if arr is None else np.ascontiguousarray(arr).tobytes())
        h.update(json.dumps(side.scene, sort_keys=True).encode())
    return h.digest()


def _old_label(rec: PairRecord) -> dict:
    kept = {k: rec.extra[k] for k in OLD_LABEL_KEYS if k in rec.extra}
    kept["label"] = rec.label
    return kept


def check_file(path: str | Path, env: str, envs: EnvTable | None = None, tick: Callable[[], None] | None = None
               ) -> Checked:  # fmt: skip
    """Pass 1: every line valid and renderable, of ``env``, and one pair's lines agreeing; ``CampaignError``
    naming the first bad line. Memory: a digest per pair, plus the old labels of a labeled file."""
    path = Path(path)
    out = Checked(path)
    try:
        for rec in read_pair_file(path, require_states=True, check_physics=True, envs=envs):
            if rec.env != env:
                raise PairFileError(path, rec.line, f"env {rec.env!r}, but the campaign is of {env!r}")
            if not finite_json(rec.extra):
                raise PairFileError(path, rec.line, "meta (or another key) nests too deeply to store")
            seen = out.first.setdefault(rec.pair_id, (rec.line, mine := digest(rec)))
            if seen[0] != rec.line and seen[1] != mine:
                raise PairFileError(path, rec.line, f"pair_id {rec.pair_id} differs from line {seen[0]}")
            if rec.label is not None:
                out.old_labels.setdefault(rec.pair_id, []).append(_old_label(rec))
            out.lines += 1
            if tick is not None:
                tick()
    except (PairFileError, OSError) as exc:
        raise CampaignError(str(exc)) from None
    if not out.first:
        raise CampaignError(f"{path}: no pairs in the file")
    return out


def pair_row(rec: PairRecord, run_id: str, k: int, old: list[dict], created_at: datetime) -> Pair:
    """The ``Pair`` row of a checked line: arrays and states in the payload, scenes, tags, meta (old labels)."""
    arrays = {}
    for name, side in (("left", rec.left), ("right", rec.right)):
        rewards = side.true_rewards if side.true_rewards is not None else np.zeros(0, np.float32)
        arrays.update({f"{name}_obs": side.observations, f"{name}_actions": side.actions,
                       f"{name}_true_rewards": rewards, f"{name}_states": side.states})  # fmt: skip
    meta = dict(rec.extra.get("meta") or {})
    if rec.run_id is not None:
        meta.setdefault("from_run", rec.run_id)  # where the pairs were made (pairs make's id, another run)
    if old:  # labeled before: kept for comparison, never counted as this campaign's labels
        meta["old_labels"] = [*meta.get("old_labels", []), *old]
    return Pair(id=rec.pair_id, run_id=run_id, env=rec.env, segment_length=rec.segment_length,
                payload=encode_payload(arrays), tags=list(rec.extra.get("tags") or []), meta=meta,
                scene={"left": rec.left.scene, "right": rec.right.scene}, created_at=created_at,
                render_status="pending", labels_wanted=k)  # fmt: skip
