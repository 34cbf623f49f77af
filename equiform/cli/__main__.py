"""``python -m equiform.cli ...``: the `equiform` command."""

from equiform.cli import main

main()
