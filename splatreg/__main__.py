"""``python -m splatreg`` runs the command line (:func:`splatreg.cli.run`)."""

from splatreg.cli import run

run()
