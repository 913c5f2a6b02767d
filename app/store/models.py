"""All SQL tables of PrefLab (sqlmodel). Timestamps are aware UTC (``app.config.utcnow``).

Ids of runs and pairs are strings.

Other parts rely on these names: the human teacher writes ``Pair`` rows and reads ``Label`` rows, the
render worker fills the ``render_*`` and ``*_clip`` fields, the learner's metrics sink inserts
``Metric`` rows and its STRAPPER step writes ``PseudoLabelRound`` / ``PseudoLabel`` rows; after each fit it
writes ``PairBelief`` rows (``app.store.beliefs``) and, after a self-training fit, ``PseudoSample`` rows with their
``Pair`` rows (``app.store.pseudo``), which only researchers' routes read.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, CheckConstraint, Column, Index, LargeBinary, UniqueConstraint, text
from sqlmodel import Field, SQLModel

from app.config import utcnow

TEACHERS = ("human", "oracle", "mixed")
PSEUDO_TEACHER = "pseudo"  # Pair.meta["teacher"] of a pseudo-label's pair (app.store.pseudo): nobody labels it
RUN_STATUSES = ("created", "running", "stopped", "finished", "failed")
RENDER_STATUSES = ("pending", "rendering", "ready", "failed", "imported")
CHOICES = ("left", "right", "equal", "skip")
LABEL_SOURCES = ("human", "oracle")
ROLES = ("annotator", "researcher")


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class Run(SQLModel, table=True):
    """One training run of the learner; its status is the switch the supervisor watches."""

    __tablename__ = "runs"
    __table_args__ = (
        CheckConstraint(_in("teacher", TEACHERS), name="ck_runs_teacher"),
        CheckConstraint(_in("status", RUN_STATUSES), name="ck_runs_status"),
    )

    id: str = Field(primary_key=True)
    env: str
    method: str
    teacher: str = "human"
    status: str = "created"
    budget: int = 0
    labels_used: int = 0
    labels_withdrawn: int = 0  # answers the learner dropped after delivery (their annotator was excluded)
    env_steps: int = 0
    audit_fraction: float = 0.1  # "mixed": share of pairs an oracle also labels, for audit
    config_json: str = "{}"
    error: str | None = None  # traceback text when status is "failed"
    waiting_labels: int = 0  # queries the learner asked and still waits for ("waiting for N labels")
    instruction: str | None = None  # what "better" means, shown to annotators; None: the env's default
    watch_first: bool = True  # answers only once both clips have played through once
    gold_first: int = 5  # a new annotator's first pairs of this run are gold; 0: no qualification
    gold_pass: int = 4  # right answers among those needed before their labels count
    gold_rate: float = 0.05  # share of gold pairs afterwards, to keep measuring accuracy
    gold_margin: float = 0.5  # automatic gold: |R_left - R_right| / (|R_left| + |R_right|) at least this
    gold_scan_at: datetime | None = None  # when its pairs were last looked through for automatic gold
    next_ask_step: int | None = None  # the learner's next query session (its heartbeat), for "next pairs in N s"
    steps_per_s: float | None = None  # the learner's recent pace, measured by its heartbeat
    campaign: bool = False  # a labeling campaign: pairs from a file, no learner (app.store.campaigns)
    # A campaign import in progress (app.store.campaign_import): until this time (renewed per chunk) the run
    # is hidden from annotators but rendered; None once it ends. Past it, the importer died: removed.
    importing_until: datetime | None = None
    import_into: str | None = None  # a staging run: the existing campaign its pairs join when the import ends
    created_at: datetime = Field(default_factory=utcnow)
    updated_at: datetime = Field(default_factory=utcnow)


class Annotator(SQLModel, table=True):
    """A person who logs in: annotators label, researchers also manage runs and data."""

    __tablename__ = "annotators"
    __table_args__ = (CheckConstraint(_in("role", ROLES), name="ck_annotators_role"),)

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True, index=True)
    role: str = "annotator"
    password_hash: str = ""  # empty: cannot log in (e.g. a name that only arrived by import)
    session_version: int = 0  # in every session cookie; bumped at logout, so older cookies stop working
    excluded: bool = False  # set by a researcher: gets no pairs, and the labels given stop reaching learners
    must_change_password: bool = False  # a password that was printed (serve's first researcher): change it first
    admin: bool = False  # may create researchers: the first researcher
    created_at: datetime = Field(default_factory=utcnow)


class LoginFailure(SQLModel, table=True):
    """One bad login, counted per key (``ip|name`` and ``name``) by every web process (RELIABILITY 26)."""

    __tablename__ = "login_failures"

    id: int | None = Field(default=None, primary_key=True)
    key: str = Field(index=True)
    at: datetime = Field(default_factory=utcnow, index=True)


# The partial indexes' conditions, as the queries write them.
_OPEN = text("labels_count < labels_wanted")
_COPY = text("gold_of IS NOT NULL")


class Pair(SQLModel, table=True):
    """Two segments to compare, their clips once rendered, and who is labeling them now."""

    __tablename__ = "pairs"
    __table_args__ = (
        Index("ix_pairs_queue", "render_status", "created_at", "id"),  # walk the queue in order, stop early
        Index("ix_pairs_reserved", "reserved_by", "reserved_until"),  # "my live reservation" lookups
        Index("ix_pairs_gold", "run_id", "gold_answer"),  # a run's gold pairs among its many others
        # A run's ordinary pairs by id without reading their rows (a payload of ~25 kB sits between a row's
        # first columns and its last): the review of labels joins 10,000 of them (app.store.review).
        Index("ix_pairs_run_gold_id", "run_id", "gold_answer", "id"),
        # Only pairs still wanting labels: the queue's walk and "has this run work" skip the answered
        # ones instead of stepping over each of them on every request (that walk grew with every label).
        # Covering the queue's pick, so SQLite's planner (no statistics) prefers it to ix_pairs_queue.
        Index("ix_pairs_open", "render_status", "created_at", "id", "run_id", "reserved_by", "reserved_until",
              "labels_count", "labels_wanted", sqlite_where=_OPEN, postgresql_where=_OPEN),
        Index("ix_pairs_open_run", "run_id", sqlite_where=_OPEN, postgresql_where=_OPEN),
        Index("ix_pairs_gold_copies", "gold_of", "id", sqlite_where=_COPY, postgresql_where=_COPY),  # a few hundred
    )

    id: str = Field(primary_key=True)  # the pair_id of the JSONL contract
    run_id: str = Field(foreign_key="runs.id", index=True)
    env: str
    segment_length: int
    payload: bytes = Field(sa_column=Column(LargeBinary, nullable=False))  # app.payload.encode_payload
    tags: list[str] = Field(default_factory=list, sa_column=Column(JSON, nullable=False))
    meta: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))
    # {"left": Env.scene(), "right": ...}: the model positions each side's states were taken in (Meta-World
    # places its object and goal per seed); None: the scene of the run's seed (app.render.worker).
    scene: dict[str, Any] | None = Field(default=None, sa_column=Column(JSON, nullable=True))
    created_at: datetime = Field(default_factory=utcnow)
    # rendering (the render worker's fields)
    render_status: str = Field(default="pending", index=True)
    render_lease_until: datetime | None = None
    render_worker: str | None = None
    render_attempts: int = 0
    render_error: str | None = None
    fps: int | None = None
    left_clip: str | None = None  # media file names (MP4 / H.264)
    right_clip: str | None = None
    left_clip_webm: str | None = None
    right_clip_webm: str | None = None
    # labeling
    labels_wanted: int = 1  # redundancy k
    labels_count: int = 0  # human labels so far (skips count: the annotator answered)
    reserved_by: int | None = Field(default=None, foreign_key="annotators.id")
    reserved_until: datetime | None = None
    shown_at: datetime | None = None  # when the current reservation handed the pair out
    # gold pairs (app.store.gold): a copy of a pair with a known answer, shown to every annotator
    gold_answer: str | None = None  # "left" or "right", in the learner's order; None: not gold
    gold_of: str | None = Field(default=None, index=True)  # the pair it copies


class LetIn(SQLModel, table=True):
    """A researcher let an annotator label a run whatever their check answers (after failing them)."""

    __tablename__ = "let_in"
    __table_args__ = (UniqueConstraint("run_id", "annotator_id", name="uq_let_in_run_annotator"),)

    id: int | None = Field(default=None, primary_key=True)
    run_id: str = Field(foreign_key="runs.id")
    annotator_id: int = Field(foreign_key="annotators.id")
    at: datetime = Field(default_factory=utcnow)


class Retest(SQLModel, table=True):
    """A researcher gave an annotator fresh checks on a run: only gold answers given after ``at`` decide
    their qualification there (the earlier ones still count in their gold accuracy)."""

    __tablename__ = "retests"
    __table_args__ = (UniqueConstraint("run_id", "annotator_id", name="uq_retests_run_annotator"),)

    id: int | None = Field(default=None, primary_key=True)
    run_id: str = Field(foreign_key="runs.id")
    annotator_id: int = Field(foreign_key="annotators.id")
    at: datetime = Field(default_factory=utcnow)


class GoldServe(SQLModel, table=True):
    """A gold pair handed to one annotator: gold pairs go to everyone, so they have no single holder."""

    __tablename__ = "gold_serves"
    __table_args__ = (UniqueConstraint("pair_id", "annotator_id", name="uq_gold_serves_pair_annotator"),)

    id: int | None = Field(default=None, primary_key=True)
    pair_id: str = Field(foreign_key="pairs.id", index=True)
    annotator_id: int = Field(foreign_key="annotators.id", index=True)
    shown_at: datetime
    until: datetime


class Label(SQLModel, table=True):
    """One answer about one pair: from a person (``annotator_id``) or from the oracle (``oracle_spec``)."""

    __tablename__ = "labels"
    __table_args__ = (
        UniqueConstraint("pair_id", "annotator_id", name="uq_labels_pair_annotator"),
        Index(
            "uq_labels_pair_oracle",
            "pair_id",
            unique=True,
            sqlite_where=text("annotator_id IS NULL"),
            postgresql_where=text("annotator_id IS NULL"),
        ),
        CheckConstraint(_in("choice", CHOICES), name="ck_labels_choice"),
        CheckConstraint(_in("source", LABEL_SOURCES), name="ck_labels_source"),
    )

    id: int | None = Field(default=None, primary_key=True)  # increasing: consumers poll "id > last seen"
    pair_id: str = Field(foreign_key="pairs.id", index=True)
    annotator_id: int | None = Field(default=None, foreign_key="annotators.id", index=True)
    source: str = "human"
    oracle_spec: str | None = None  # e.g. "scripted(beta=inf)" for oracle labels
    choice: str
    created_at: datetime = Field(default_factory=utcnow, index=True)
    response_ms: int | None = None
    swapped: bool | None = None  # human labels: the learner's right clip was shown on the left (choice is mapped back)
    excluded: bool = False  # its annotator was excluded: kept, flagged in the export, never given to a learner


class Metric(SQLModel, table=True):
    """One point of a run's learning curve, inserted by the learner's metrics sink."""

    __tablename__ = "metrics"

    id: int | None = Field(default=None, primary_key=True)
    run_id: str = Field(foreign_key="runs.id", index=True)
    kind: str = "train"  # "train": a training episode or a feedback session; "eval": a deterministic evaluation
    env_step: int
    labels_used: int = 0
    episode_return: float | None = None
    success: float | None = None
    reward_accuracy: float | None = None
    created_at: datetime = Field(default_factory=utcnow)


class PseudoLabelRound(SQLModel, table=True):
    """A pseudo-labeling round: confidences, how many distinct unlabeled pairs were kept, how many were right."""

    __tablename__ = "pseudo_label_rounds"
    __table_args__ = (UniqueConstraint("run_id", "round", name="uq_pseudo_rounds_run_round"),)

    id: int | None = Field(default=None, primary_key=True)
    run_id: str = Field(foreign_key="runs.id", index=True)
    round: int
    n_candidates: int
    n_passed: int
    threshold: float
    histogram: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON, nullable=False))
    """``{"edges": [...], "counts": [...]}`` of teacher confidence max(p, 1-p)."""
    accuracy: float | None = None
    """Share of the kept pseudo-labels that agree with the simulator's true reward (never shown to annotators)."""
    env_step: int | None = None
    labels_used: int | None = None
    created_at: datetime = Field(default_factory=utcnow)


class PseudoLabel(SQLModel, table=True):
    """A pseudo-label, kept apart from ``Label`` so human exports never include it (RELIABILITY 15)."""

    __tablename__ = "pseudo_labels"

    id: int | None = Field(default=None, primary_key=True)
    round_id: int = Field(foreign_key="pseudo_label_rounds.id", index=True)
    segment_ref: str  # buffer indices of the two segments, e.g. "1200:4050"
    prob_left: float
    passed: bool = False


class PairBelief(SQLModel, table=True):
    """What the reward model believed about a pair after one fit (``learner.metrics.Beliefs``), in the
    learner's order: P[left ≻ right] and per-step r̂ strips. Versioned by ``fit``; ``app.store.beliefs``
    keeps a run's newest ``KEEP_FITS`` fits. Researchers only: no annotator route reads this table."""

    __tablename__ = "pair_beliefs"
    __table_args__ = (
        UniqueConstraint("pair_id", "fit", name="uq_pair_beliefs_pair_fit"),  # also the review's join
        Index("ix_pair_beliefs_run_fit", "run_id", "fit"),  # a run's newest fit; pruning
    )

    id: int | None = Field(default=None, primary_key=True)
    run_id: str = Field(foreign_key="runs.id")
    pair_id: str = Field(foreign_key="pairs.id")
    fit: int  # the learner's fit count that made it (1: the first fit); higher is newer
    env_step: int
    p_left: float  # ensemble-mean P[left ≻ right] over the judged steps
    p_std: float  # its std across members (ensemble spread)
    steps: int  # H, the strips' length
    strips: bytes = Field(sa_column=Column(LargeBinary, nullable=False))
    """float16 ``(4, H)``: left mean, left std, right mean, right std of r̂ per step (``beliefs.encode_strips``)."""
    created_at: datetime = Field(default_factory=utcnow)


class PseudoSample(SQLModel, table=True):
    """One pseudo-label of a fit's watched sample (``learner.metrics.PseudoLabels``): its pair is a ``Pair`` row
    (``meta.teacher = "pseudo"``, ``labels_wanted = 0``) that the render workers render and no queue serves.
    Versioned by ``fit``; ``app.store.pseudo`` keeps a run's newest ``KEEP_SAMPLE_FITS`` fits. Researchers only."""

    __tablename__ = "pseudo_samples"
    __table_args__ = (Index("ix_pseudo_samples_run_fit", "run_id", "fit"),)  # a run's newest fit; pruning

    id: int | None = Field(default=None, primary_key=True)
    run_id: str = Field(foreign_key="runs.id")
    pair_id: str = Field(foreign_key="pairs.id", unique=True)
    fit: int  # the learner's fit count that made it; higher is newer
    env_step: int
    round: int  # the self-training round whose teacher labeled it (1: the first)
    p_teacher: float  # the teacher's soft label P[left ≻ right] (what the student trained on)
    confidence: float  # max(P, 1 - P) of that label
    p_student: float  # the fitted model's ensemble-mean P[left ≻ right]
    p_student_std: float
    truth: float | None = None  # the simulator's y from true rewards: 1 left, 0 right; None a tie
    kept: int  # pseudo-labels kept in that round, the sample drawn from them
    candidates: int  # unlabeled pairs that round's teacher labeled
    steps: int  # H, the strips' length
    strips: bytes = Field(sa_column=Column(LargeBinary, nullable=False))
    """The fitted model's r̂ per step, as ``PairBelief.strips`` (``beliefs.encode_strips``)."""
    created_at: datetime = Field(default_factory=utcnow)


class LearnerLease(SQLModel, table=True):
    """The one learner process allowed to train a run (RELIABILITY 21): renewed by heartbeat, expires.

    A second learner for the run refuses to start while ``expires_at`` is in the future; a dead one's
    lease simply runs out (or its supervisor, who saw it die, deletes it).
    """

    __tablename__ = "learner_leases"

    run_id: str = Field(foreign_key="runs.id", primary_key=True)
    holder: str  # "host:pid" of the learner process
    pid: int | None = None
    started_at: datetime = Field(default_factory=utcnow)
    heartbeat_at: datetime = Field(default_factory=utcnow)
    expires_at: datetime = Field(default_factory=utcnow)
    resumed_step: int | None = None  # env steps of the checkpoint it resumed from (0: a fresh learner)
    resumed_labels: int | None = None  # labels_used of that checkpoint


class Clip(SQLModel, table=True):
    """A rendered clip's bytes, for deployments whose web processes share no folder with the render
    workers (a server database: ``app.store.clips``). With SQLite, clips are files only."""

    __tablename__ = "clips"

    name: str = Field(primary_key=True)  # the media file name the pair's *_clip fields carry
    data: bytes = Field(sa_column=Column(LargeBinary, nullable=False))
    created_at: datetime = Field(default_factory=utcnow)


class SharedSecret(SQLModel, table=True):
    """The session-signing and side-drawing key of a deployment on a server database: every web process
    on every host must use the same one (``app.store.shared``)."""

    __tablename__ = "shared_secrets"

    name: str = Field(primary_key=True)
    value: str
    created_at: datetime = Field(default_factory=utcnow)
