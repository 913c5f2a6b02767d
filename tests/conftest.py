"""Shared test setup: headless GL, one torch thread (two cores are shared by the suite's processes)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(1)
