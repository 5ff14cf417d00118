"""The base of lyrn's domain errors: a bad file, a bad argument or unusable hardware, each with a message
that names the thing and the problem. The CLI prints these as one line (no traceback)."""

from __future__ import annotations


class LyrnError(Exception):
    """A domain error whose message is meant for the user as it is."""
