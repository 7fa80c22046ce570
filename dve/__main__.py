"""Allow ``python -m dve``."""

from dve.cli import main

main()
