"""Shared test set-up: no telemetry, the three tiers, and where ../shared/ is."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Set before anything imports depthai: its import otherwise looks up a telemetry host.
os.environ["DEPTHAI_TELEMETRY"] = "0"

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared/`` beside the clone; tests that need it skip where a user's clone has none."""
    if not SHARED.is_dir():
        pytest.skip(f"needs {SHARED} (models for tests), which this clone does not have")
    return SHARED


@pytest.fixture(scope="session")
def face_landmarker_model(shared_dir: Path) -> Path:
    path = shared_dir / "models" / "face_landmarker.task"
    if not path.is_file():
        pytest.skip(f"needs MediaPipe's face landmarker at {path}")
    return path


@pytest.fixture(scope="session")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained causal model exported to ONNX (seed 0): for tests of the plumbing and
    the scoring, not of accuracy. A test module that needs another model defines its own."""
    import torch

    from inference.export import export_onnx
    from inference.features import NormStats
    from inference.model import AVNet, NetConfig

    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("untrained_model")
    return export_onnx(AVNet(NetConfig(context="causal")), NormStats.identity(), d / "m.onnx")
