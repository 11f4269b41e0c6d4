"""How files a run read are named in what it writes (cards, journals, summaries).

What a run records is read by people on other machines and committed with the project, so a path
is written relative to the working directory (``data/pusht``, ``../data/pusht``), never as an
absolute path that names one machine's folders. Nothing is loaded back through these names:
identities are content hashes.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["recorded_path"]


def recorded_path(path) -> str:
    """``path`` relative to the working directory, as a run records it.

    Examples:
        >>> recorded_path(Path.cwd() / "data" / "pusht")
        'data/pusht'
        >>> recorded_path("checkpoints/../checkpoints/cube.json")
        'checkpoints/cube.json'
    """
    return Path(os.path.relpath(Path(path).resolve(), Path.cwd().resolve())).as_posix()
