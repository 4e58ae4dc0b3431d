"""Errors the command line reports as one clear line (exit 2), never as a traceback."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user (a file, a flag, a value): printed as one clear line, exit 2."""
