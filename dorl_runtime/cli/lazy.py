"""Sub-command parsers that add their options on first use.

`dorl --help` lists every sub-command from its name and one-line help alone; a command's options,
and the modules they need (the agent options load Zenoh, for one), are added only when that
command is parsed or its help or usage is printed. Every sub-command of `dorl` is one of these
(`add_subparsers(parser_class=CommandParser)`); `sub.add_parser(NAME, help=..., options=FN)`
defers `FN(parser)`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any


class CommandParser(argparse.ArgumentParser):
    """An `ArgumentParser` that calls `options(self)` once, before it first parses, or formats
    its help or usage."""

    def __init__(self, *args: Any, options: Callable[[argparse.ArgumentParser], None] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._pending_options = options

    def add_options(self) -> None:
        """Add the deferred options now (no-op once done)."""
        options, self._pending_options = self._pending_options, None
        if options is not None:
            options(self)

    def parse_known_args(self, args: Sequence[str] | None = None, namespace: Any = None):  # type: ignore[override]
        self.add_options()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self.add_options()
        return super().format_usage()

    def format_help(self) -> str:
        self.add_options()
        return super().format_help()
