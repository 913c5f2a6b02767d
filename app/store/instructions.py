"""What "better" means, per env: the default task instruction an annotator reads, and a run's own.

A researcher may give a run its own wording (``Run.instruction``); otherwise the env's default below
is shown. The wording names what the true reward measures, without numbers an annotator cannot see.
"""

from __future__ import annotations

from app.store.models import Run

DEFAULT_INSTRUCTIONS: dict[str, str] = {
    "walker_walk": "The better clip walks forward faster while staying upright.",
    "quadruped_walk": "The better clip moves forward faster on its four legs without flipping over.",
    "cheetah_run": "The better clip runs forward faster.",
    "cartpole_swingup": "The better clip swings the pole up and keeps it upright, the cart near the centre.",
    "button-press": "The better clip moves the gripper to the button and presses it in sooner.",
    "window-open": "The better clip slides the window open further, sooner.",
    "drawer-open": "The better clip pulls the drawer open further, sooner.",
    "door-open": "The better clip swings the door open further, sooner.",
}
GENERIC = "The better clip makes more progress on the task."
MAX_CHARS = 500


def instruction_of(run: Run | None, env: str) -> str:
    """The instruction annotators see for ``run`` (its own, else the env's default)."""
    if run is not None and run.instruction:
        return run.instruction
    return DEFAULT_INSTRUCTIONS.get(env, GENERIC)
