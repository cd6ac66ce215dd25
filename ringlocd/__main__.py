"""``python -m ringlocd`` runs the CLI."""

from ringlocd.cli import main

raise SystemExit(main())
