"""Demonstration datasets: the zarr episode store and its summaries."""

from tacimag.data.store import DatasetError, EpisodeStore

__all__ = ["DatasetError", "EpisodeStore"]
