"""Stored segment states -> frames (learner.envs) -> encoded clips, and the worker that renders pending pairs."""
