"""BuiltOnDemand: a per-object helper loaded from its cache, or built once in the background (None meanwhile)."""

from __future__ import annotations

import logging
import threading

from busutil import wait_until

from rbpose.gpu_worker.on_demand import BuiltOnDemand

LOG = logging.getLogger("test.on_demand")


def test_a_missing_helper_is_built_once_in_the_background_and_none_is_answered_meanwhile():
    cache: dict[str, str] = {"a": "A from the cache"}
    release = threading.Event()
    builds: list[str] = []

    def load(name: str) -> str:
        if name not in cache:
            raise FileNotFoundError(name)
        return cache[name]

    def build(name: str) -> str:
        builds.append(name)
        release.wait(10)
        cache[name] = f"{name.upper()} built"
        return cache[name]

    lazy = BuiltOnDemand(["a", "b"], load, build, "test helper", LOG)
    assert lazy.preload() == ["a"] and lazy.get("a") == "A from the cache"
    assert lazy.get("b") is None and lazy.get("b") is None  # being built: one build, None meanwhile
    release.set()
    wait_until(lambda: lazy.get("b") is not None, 10, what="the background build")
    assert lazy.get("b") == "B built" and builds == ["b"]
    assert lazy.get("unknown") is None and builds == ["b"]
    lazy.drop("a")
    assert lazy.get("a") is None


def test_an_unreadable_or_unbuildable_helper_is_none_for_good(caplog):
    def load(name: str) -> str:
        if name == "broken":
            raise RuntimeError("model.json unreadable")
        raise ValueError("damaged")

    def build(name: str) -> str:
        raise OSError("no renderer here")

    lazy = BuiltOnDemand(["broken", "nomesh"], load, build, "test helper", LOG)
    with caplog.at_level(logging.WARNING, logger="test.on_demand"):
        assert lazy.get("broken") is None
        assert lazy.get("nomesh") is None
        wait_until(lambda: "could not build" in caplog.text, 10, what="the failed build's warning")
    assert "model.json unreadable" in caplog.text and lazy.get("nomesh") is None
    off = BuiltOnDemand(["x"], load, build, "test helper", LOG, build_missing=False)
    assert off.get("x") is None and off.get("x") is None
