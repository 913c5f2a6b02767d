"""Reading request input at the edge: a JSON object without NaN/Infinity, numbers within a range
(RELIABILITY 27). Anything else is a 400 with a one-line message, before anything is written."""

from __future__ import annotations

import json
import math

from flask import abort, request

from app.store.validate import finite_json

#: Deepest JSON body any route takes (a run's config is 3 levels).
MAX_BODY_DEPTH = 32


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed in JSON")


def json_body() -> dict:
    """The request's JSON object; 400 unless the body is one (NaN, Infinity refused)."""
    try:
        body = json.loads(request.get_data(cache=True) or b"null", parse_constant=_no_constant)
    except ValueError as exc:  # JSONDecodeError and the NaN refusal both
        abort(400, f"body must be a JSON object ({exc})" if "allowed" in str(exc) else "body must be a JSON object")
    except RecursionError:  # '[' * 100000: the decoder gives up before the body's cap does (RELIABILITY 37)
        abort(400, "body is nested too deeply")
    if not isinstance(body, dict):
        abort(400, "body must be a JSON object")
    if not finite_json(body, MAX_BODY_DEPTH):  # nothing downstream (json.dumps of a config) may recurse on it
        abort(400, f"body is nested too deeply (at most {MAX_BODY_DEPTH} levels)")
    return body


def int_in(value: object, name: str, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi]; 400 otherwise (bools are not numbers here)."""
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        abort(400, f"{name} must be an integer from {lo} to {hi}")
    return value


def float_in(value: object, name: str, lo: float, hi: float) -> float:
    """``value`` as a finite float in [lo, hi]; 400 otherwise."""
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value) \
            or not lo <= value <= hi:  # fmt: skip
        abort(400, f"{name} must be a number from {lo:g} to {hi:g}")
    return float(value)


def int_arg(name: str, lo: int, hi: int, default: int) -> int:
    """Query-string ``name`` as an int in [lo, hi] (``default`` when absent); 400 otherwise."""
    raw = request.args.get(name)
    if raw is None or raw == "":
        return default
    try:
        value = int(raw)
    except ValueError:
        abort(400, f"{name} must be an integer from {lo} to {hi}")
    return int_in(value, name, lo, hi)
