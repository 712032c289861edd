"""``python -m formation``: the CLI. Floor 5."""

from formation.cli import main

main()
