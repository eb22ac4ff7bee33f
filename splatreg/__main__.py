"""``python -m splatreg`` runs the command line (:func:`splatreg.cli.main`)."""

from splatreg.cli import main

raise SystemExit(main())
