"""The names a run may use (envs, loop methods), without importing MuJoCo or torch: the web side
validates run requests with them. ``tests/learner/test_config.py`` keeps them equal to the registries."""

ENV_NAMES = ("walker_walk", "quadruped_walk", "cheetah_run", "cartpole_swingup", "button-press", "window-open",
             "drawer-open", "door-open")  # fmt: skip
"""Keys of ``learner.envs.ENVS``."""
METAWORLD_ENVS = ("button-press", "window-open", "drawer-open", "door-open")
"""The Meta-World ones (rewards up to 10 a step; DeepMind Control's up to 1)."""
LOOP_METHODS = ("sac", "pebble", "pl", "surf", "cr", "fixmatch", "ns", "strapper", "strapper-paper")
"""``learner.loop.METHODS``: ``sac`` (the true reward) and the reward-learning methods."""
