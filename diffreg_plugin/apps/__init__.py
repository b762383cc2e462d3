"""User-facing commands built on the reference hosts: ``demo``, ``match``, ``register``.

Each module holds one command's work (the ``diffreg`` CLI imports it on demand); the shipped
weights they load live in :data:`WEIGHTS_DIR`.
"""

from pathlib import Path

#: The folder of the shipped demo weights (``rigid3d.pt``, ``nonrigid3d.pt``, ``image2d.pt``).
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
