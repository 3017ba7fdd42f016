"""``python -m iloco`` is the ``iloco`` command."""

from iloco.cli import main

main()
