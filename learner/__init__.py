"""PrefLab's learner: PEBBLE + STRAPPER preference-based RL, free of any web or SQL code."""
