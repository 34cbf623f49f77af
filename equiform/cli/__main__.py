"""``python -m equiform.cli ...``: the `equiform` command."""

from equiform.cli.main import main

main()
