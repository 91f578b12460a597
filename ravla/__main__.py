"""``python -m ravla ...`` is the ``ravla`` command (what ``torchrun -m ravla compose SPEC`` runs)."""

from ravla.cli import main

main()
