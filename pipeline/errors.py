"""Errors a user can cause.

Every error that bad input, a bad config or a missing model can produce is a subclass of
`S2Error`; its message names the file, episode, topic or key involved and says what to do.
The CLI and the stage scripts print it as one line and exit with status 2.
"""

from __future__ import annotations


class S2Error(Exception):
    """Root of every error a user can cause; the message is meant for a person."""


class ConfigError(S2Error):
    """params.yaml (or a command-line option) is missing a key, misspells one or has a bad value."""


class SourceError(S2Error):
    """An input recording (HDF5 file, bag) cannot be imported as it is."""


class StoreError(S2Error):
    """A zarr store is missing, of an unknown kind or version, or in the way of an output."""


class ModelError(S2Error):
    """A model cannot be found or loaded."""
