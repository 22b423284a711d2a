"""The package's one exception hierarchy.

Everything a user can get wrong (a file, a key, a value) raises a subclass of
:class:`ExploreSlamError`; the command line turns it into one line on stderr and
exit code 2. Any other exception is a bug and exits with code 1.
"""

from __future__ import annotations


class ExploreSlamError(Exception):
    """Base class of every error caused by bad input or configuration."""


class ConfigError(ExploreSlamError):
    """An unknown key, a value out of range or a malformed config file."""


class WorldError(ExploreSlamError):
    """A world file that cannot be loaded or a start pose that cannot be used."""


class RunFolderError(ExploreSlamError):
    """An output folder that cannot be written or already holds another run."""
