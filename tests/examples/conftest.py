"""Fixtures of the example tests: a second object model, so that two objects can be tracked."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

SECOND_OBJECT = "003_cracker_box"


@pytest.fixture(scope="session")
def second_model(tmp_path_factory) -> Path:
    """The shipped model of ``003_cracker_box`` if there is one, else a tiny one trained with ``rbpose train``
    (about 10 s; enough for plumbing, not for accuracy)."""
    shipped = REPO / "src" / "rbpose" / "models" / SECOND_OBJECT
    if all((shipped / f).is_file() for f in ("model.json", "encoder.pt", "codebook.npz")):
        return shipped
    out = tmp_path_factory.mktemp("models2") / SECOND_OBJECT
    subprocess.run(
        [sys.executable, "-m", "rbpose.services.cli", "train", "--object", SECOND_OBJECT, "--iters", "10",
         "--views", "64", "--batch", "16", "--spacing", "30", "--out", str(out), "--threads", "1", "--no-progress"],
        check=True, capture_output=True,
    )
    return out
