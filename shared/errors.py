"""The one base of flextrack's expected failures (the user's or the environment's, not bugs).

The CLI turns any `FlextrackError` into one clear line and exit status 1, so a new error
class only has to derive from it. It lives in shared/ because shared modules raise such
errors (a refused request, an unreadable dataset or robot description) in every process.
Each subclass also keeps its historical builtin base (RuntimeError, ValueError, ...), so
existing `except` clauses still catch it.
"""

from __future__ import annotations


class FlextrackError(Exception):
    """An expected failure whose message is meant for the person at the terminal."""


class ConfigError(FlextrackError, ValueError):
    """A configuration (a command-line option, a config file, a registry entry) that cannot
    be used; the message says which value and what would be accepted."""
