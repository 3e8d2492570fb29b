"""Per-object helpers of the GPU worker that come from files built on first use (a refiner's viewpoint model,
the codebook's depth views): :class:`BuiltOnDemand` loads one from its cache when first asked for, and when the
cache has none builds it once in a background thread, answering None meanwhile — a request is never held up by
a build (seconds to tens of seconds on a CPU)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable
from typing import Generic, TypeVar

__all__ = ["BuiltOnDemand"]

T = TypeVar("T")


class BuiltOnDemand(Generic[T]):
    """``load(name)`` returns the object's helper from the cache or raises FileNotFoundError / ValueError
    (missing or damaged: then ``build(name)`` runs in a thread, unless ``build_missing`` is False); any other
    error means the object has none (logged once, None for good). ``names``: the objects that may have one;
    ``what``: what the helper is, for the log."""

    def __init__(self, names: Iterable[str], load: Callable[[str], T], build: Callable[[str], T], what: str,
                 logger: logging.Logger, build_missing: bool = True) -> None:
        self.names = set(names)
        self._load, self._build, self.what, self.log = load, build, what, logger
        self.build_missing = build_missing
        self._made: dict[str, T | None] = {}
        self._building: set[str] = set()
        self._lock = threading.Lock()

    def preload(self) -> list[str]:
        """Load every helper already in the cache (no builds); the objects that have one."""
        for name in sorted(self.names):
            with self._lock:
                if name not in self._made:
                    try:
                        self._made[name] = self._load(name)
                    except Exception:  # noqa: BLE001 - missing, damaged or unreadable: settled on first use
                        pass
        return sorted(k for k, v in self._made.items() if v is not None)

    def get(self, name: str) -> T | None:
        """The object's helper, or None while it is missing (a build is then started) or when it has none."""
        with self._lock:
            if name in self._made:
                return self._made[name]
            if name not in self.names or name in self._building:
                return None
            try:
                self._made[name] = self._load(name)
                return self._made[name]
            except (FileNotFoundError, ValueError):
                pass
            except Exception as exc:  # noqa: BLE001 - e.g. an unreadable model.json: none for this object
                self.log.warning("%s: no %s (%s)", name, self.what, exc)
                self._made[name] = None
                return None
            if not self.build_missing:
                return None
            self._building.add(name)
        threading.Thread(target=self._build_now, args=(name,), name=f"build-{name}", daemon=True).start()
        return None

    def drop(self, name: str) -> None:
        """Do without the object's helper from now on (found unusable)."""
        with self._lock:
            self._made[name] = None

    def _build_now(self, name: str) -> None:
        try:
            made = self._build(name)
        except Exception as exc:  # noqa: BLE001 - no mesh on this machine, no renderer, ...
            self.log.warning("%s: could not build its %s, none for it (%s)", name, self.what, exc)
            made = None
        with self._lock:
            self._made[name] = made
            self._building.discard(name)
