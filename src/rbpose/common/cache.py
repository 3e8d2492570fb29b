"""Files built once on first use and shared by every process: ``load_or_build``.

A derived file (a codebook's depth views, a viewpoint model) is loaded when it is there; when it is missing
or damaged it is built under a file lock, so that concurrent processes build it once and the others load
what the first one wrote.
"""

from __future__ import annotations

import fcntl
import logging
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

__all__ = ["load_or_build"]

T = TypeVar("T")


def load_or_build(load: Callable[[], T], build: Callable[[], T], lock_path: Path, logger: logging.Logger) -> T:
    """``load()``, or, when it raises FileNotFoundError (missing) or ValueError (damaged: logged), ``build()``
    under an exclusive lock on ``lock_path`` (its folder is created) — after loading once more inside the lock,
    in case another process built it meanwhile. ``build`` writes the file and returns what it built."""
    try:
        return load()
    except FileNotFoundError:
        pass
    except ValueError as exc:
        logger.warning("rebuilding %s", exc)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            return load()
        except (FileNotFoundError, ValueError):
            pass
        return build()
