"""Boundary: the ``splatreg`` command line. :mod:`splatreg.cli.app` parses and dispatches
(``info``, ``align``, ``merge``, ``demo``, ``warmup``), :mod:`splatreg.cli.commands` runs the
registration commands with progress on stderr, :mod:`splatreg.cli.warmup` pre-builds the
compiled programs into the persistent cache."""

from splatreg.cli.app import build_parser, main, run

__all__ = ["build_parser", "main", "run"]
