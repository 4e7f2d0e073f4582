"""Errors of the learning stack that need no torch import to catch."""


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, or does not match what loads it."""
