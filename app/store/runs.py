"""Runs as the researcher steers them: list, create, start/stop, switch teacher; metrics for plots.

These functions only change database state. The supervisor (``app/supervisor.py``) watches it: a run
whose status becomes ``running`` gets a learner process, one set to ``stopped`` has its learner told
to checkpoint and exit; the learner itself sets ``finished`` / ``failed`` (with ``error``).
"""

from __future__ import annotations

import json
import uuid
from datetime import datetime

from sqlalchemy import func, or_, select, update
from sqlmodel import Session

from app.config import iso_z
from app.store.instructions import MAX_CHARS, instruction_of
from app.store.models import TEACHERS, Metric, PseudoLabelRound, Run
from app.store.queries import QueueError

#: status -> statuses a researcher may move it to
TRANSITIONS: dict[str, dict[str, tuple[str, ...]]] = {
    "start": {"running": ("created", "stopped", "failed")},
    "stop": {"stopped": ("created", "running")},
}


def run_public(run: Run) -> dict:
    """The ``GET /api/runs`` shape of one run (plus a few extras the dashboard shows)."""
    return {
        "run_id": run.id,
        "env": run.env,
        "method": run.method,
        "teacher": run.teacher,
        "status": run.status,
        "env_steps": run.env_steps,
        "labels_used": run.labels_used,
        "budget": run.budget,
        "waiting_labels": run.waiting_labels,
        "audit_fraction": run.audit_fraction,
        "error": run.error,
        "instruction": instruction_of(run, run.env),
        "watch_first": run.watch_first is not False,
        "labels_withdrawn": run.labels_withdrawn or 0,
        **{key: getattr(run, key) for key in GOLD_SETTINGS},
        "campaign": bool(run.campaign),
        "importing": run.importing_until is not None,  # its pairs are still being imported: it cannot start
        "updated_at": iso_z(run.updated_at),
    }


APP_KEYS = ("preset", "set", "labels_wanted")  # config_json keys that are not learner config fields


def run_config(run: Run):
    """The run's ``RunConfig``: ``config_json`` is ``{"preset": "cpu", "set": ["KEY=VALUE", ...], ...}``.

    Other keys of the object are overrides too (``{"unsup_steps": 500}``); env, method and a non-zero
    budget come from the run's columns; runs that ask people get ``ask_early``, ``fit_in_background`` and
    ``first_ask_step`` (the end of the random steps) unless the config says.
    """
    from learner.config import apply_overrides, preset

    raw = json.loads(run.config_json or "{}")
    cfg = preset(raw.get("preset", "cpu"), run.env)
    sets = [f"env={run.env}", f"method={run.method}"]
    sets += [f"{k}={v}" for k, v in raw.items() if k not in APP_KEYS]
    sets += list(raw.get("set", []))
    # People should not wait for a session point, a fit, or pre-training: their first pairs come from the
    # random steps (``first_ask_step``: seconds after Start instead of a minute or more).
    people = {"ask_early": "true", "fit_in_background": "true", "first_ask_step": str(cfg.loop.seed_steps)}
    for key, value in people.items():
        if run.teacher != "oracle" and not any(x.startswith(f"{key}=") for x in sets):
            sets.insert(2, f"{key}={value}")
    if run.budget:
        sets.append(f"budget={run.budget}")
    return apply_overrides(cfg, sets)


def list_runs(s: Session) -> list[Run]:
    """All runs, newest first; not the staging runs of imports into existing campaigns (app.store.campaign_import)."""
    return list(s.exec(select(Run).where(Run.import_into.is_(None)).order_by(Run.created_at.desc(), Run.id)).scalars())


def create_run(
    s: Session,
    env: str,
    method: str,
    teacher: str,
    budget: int,
    config: dict,
    now: datetime,
    run_id: str | None = None,
    instruction: str | None = None,
) -> Run:
    """Add a run in status ``created`` (the supervisor starts it once it is set to ``running``)."""
    if teacher not in TEACHERS:
        raise QueueError(400, f"teacher must be one of {', '.join(TEACHERS)}")
    _check_instruction(instruction)
    try:
        config_json = json.dumps(config, sort_keys=True, allow_nan=False)
    except ValueError as exc:
        raise QueueError(400, "config must not hold NaN or Infinity") from exc
    run = Run(
        id=run_id or uuid.uuid4().hex[:12],
        env=env,
        method=method,
        teacher=teacher,
        budget=budget,
        config_json=config_json,
        instruction=(instruction or "").strip() or None,
        created_at=now,
        updated_at=now,
    )
    s.add(run)
    s.flush()
    return run


_UNSET = object()


def _check_instruction(text: object) -> None:
    if text is not None and (not isinstance(text, str) or len(text.strip()) > MAX_CHARS):
        raise QueueError(400, f"instruction must be text of at most {MAX_CHARS} characters")


#: Gold-pair settings of a run (app.store.gold) and their ranges: (type, low, high).
GOLD_SETTINGS = {"gold_first": (int, 0, 50), "gold_pass": (int, 0, 50), "gold_rate": (float, 0.0, 0.5),
                 "gold_margin": (float, 0.0, 1.0)}  # fmt: skip


def _check_gold(gold: dict) -> None:
    for key, value in gold.items():
        kind, low, high = GOLD_SETTINGS[key]
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or (kind is int and not float(value).is_integer()) or not low <= value <= high:
            raise QueueError(400, f"{key} must be a{'n integer' if kind is int else ' number'} in [{low}, {high}]")


def set_labeling(s: Session, run_id: str, now: datetime, instruction: object = _UNSET,
                 watch_first: object = _UNSET, **gold: object) -> Run:  # fmt: skip
    """Change how a run is labeled: its instruction (empty or None: the env's default), whether
    answers wait until both clips have played once, its gold-pair settings (``GOLD_SETTINGS``); a field
    not given stays. 404 unknown run, 400 out of range."""
    if instruction is not _UNSET:
        _check_instruction(instruction)
    if watch_first is not _UNSET and not isinstance(watch_first, bool):
        raise QueueError(400, "watch_first must be true or false")
    _check_gold(gold)
    run = s.get(Run, run_id)
    if run is None:
        raise QueueError(404, "unknown run")
    for key, value in gold.items():
        setattr(run, key, GOLD_SETTINGS[key][0](value))
    if run.gold_first == 0:
        run.gold_pass = 0  # no qualification: whatever pass mark came with it means nothing
    if run.gold_pass > run.gold_first:
        if "gold_pass" in gold:
            raise QueueError(400, f"gold_pass ({run.gold_pass}) cannot exceed gold_first ({run.gold_first}): "
                             f"lower \"pass with\" to at most {run.gold_first}, or raise \"qualify on the first\"")
        run.gold_pass = run.gold_first  # fewer check pairs, and the pass mark was not given: all of them
    if instruction is not _UNSET:
        run.instruction = (instruction or "").strip() or None  # type: ignore[union-attr]
    if watch_first is not _UNSET:
        run.watch_first = watch_first  # type: ignore[assignment]
    run.updated_at = now
    s.add(run)
    s.flush()
    return run


def change_status(s: Session, run_id: str, action: str, now: datetime, max_running: int | None = None) -> Run:
    """``action`` is "start" or "stop"; 404 unknown run, 409 when the run's status does not allow it, or
    when ``max_running`` runs are running already (each costs a learner process: RELIABILITY 38; campaigns,
    which have none, are not counted)."""
    ((target, allowed),) = TRANSITIONS[action].items()
    where = [Run.id == run_id, Run.status.in_(allowed)]
    if target == "running":  # a campaign still being imported opens when its import ends, all of it at once
        where.append(Run.importing_until.is_(None))
    if target == "running" and max_running is not None:  # counted in the same statement as the change
        # A campaign has no learner process: it neither counts toward the cap nor waits for it.
        learning = select(func.count()).select_from(Run).where(Run.status == "running", Run.campaign.is_not(True))
        where.append(or_(Run.campaign.is_(True), learning.scalar_subquery() < max_running))
    changed = s.exec(update(Run).where(*where).values(status=target, updated_at=now)).rowcount
    run = s.get(Run, run_id, populate_existing=True)
    if run is None:
        raise QueueError(404, "unknown run")
    if changed != 1:
        if run.importing_until is not None and target == "running":
            raise QueueError(409, "its pairs are still being imported: it opens when the import ends")
        if run.status in allowed:
            raise QueueError(409, f"{max_running} runs are running already, the most this deployment allows "
                             "(PREFLAB_MAX_RUNNING_RUNS): stop one first")  # fmt: skip
        raise QueueError(409, f"cannot {action} a run that is {run.status}")
    return run


def set_teacher(
    s: Session, run_id: str, teacher: str, now: datetime, audit_fraction: float | None = None
) -> Run:
    """Switch who labels a run's queries: ``human``, ``oracle`` or ``mixed`` (oracle audits a share)."""
    if teacher not in TEACHERS:
        raise QueueError(400, f"teacher must be one of {', '.join(TEACHERS)}")
    if audit_fraction is not None and not 0.0 <= audit_fraction <= 1.0:
        raise QueueError(400, "audit_fraction must be between 0 and 1")
    run = s.get(Run, run_id)
    if run is None:
        raise QueueError(404, "unknown run")
    run.teacher, run.updated_at = teacher, now
    if audit_fraction is not None:
        run.audit_fraction = audit_fraction
    s.add(run)
    s.flush()
    return run


def metrics_after(s: Session, run_id: str, after_id: int = 0, limit: int = 5000) -> list[dict]:
    """Learning-curve points of a run with id > ``after_id`` (the page polls incrementally)."""
    rows = s.exec(
        select(Metric).where(Metric.run_id == run_id, Metric.id > after_id).order_by(Metric.id).limit(limit)
    ).scalars()
    return [
        {
            "id": m.id,
            "kind": m.kind,
            "env_step": m.env_step,
            "labels_used": m.labels_used,
            "episode_return": m.episode_return,
            "success": m.success,
            "reward_accuracy": m.reward_accuracy,
        }
        for m in rows
    ]


def pseudo_rounds(s: Session, run_id: str, last: int = 20) -> list[dict]:
    """The latest pseudo-labeling rounds of a run, newest last."""
    rows = list(
        s.exec(
            select(PseudoLabelRound)
            .where(PseudoLabelRound.run_id == run_id)
            .order_by(PseudoLabelRound.round.desc())
            .limit(last)
        ).scalars()
    )
    return [
        {
            "round": r.round,
            "n_candidates": r.n_candidates,
            "n_passed": r.n_passed,
            "threshold": r.threshold,
            "histogram": r.histogram,
            "accuracy": r.accuracy,
            "env_step": r.env_step,
            "labels_used": r.labels_used,
        }
        for r in reversed(rows)
    ]
