import os
from pathlib import Path

import pytest

from onepose.features.extractors import set_xfeat_runtime, xfeat_runtime

_REPO = Path(__file__).resolve().parents[1]


def shared_data_root() -> Path | None:
    """ONEPOSE_SHARED_DATA, else ../shared/data next to the repository, else None."""
    env = os.environ.get("ONEPOSE_SHARED_DATA")
    root = Path(env) if env else _REPO.parent / "shared" / "data"
    return root if root.is_dir() else None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = shared_data_root()
    if root is None:
        pytest.skip("shared data not found: set ONEPOSE_SHARED_DATA to the folder holding bop/ and meshes/")
    return root


@pytest.fixture(scope="session")
def lmo_root(shared_data: Path) -> Path:
    root = shared_data / "bop" / "lmo"
    if not (root / "test" / "000002").is_dir():
        pytest.skip(f"LM-O scene 2 not found under {root}")
    return root


@pytest.fixture(autouse=True)
def torch_xfeat_runtime():
    """Tests expect torch's features; one that runs the CLI (which picks the fastest runtime, as the services
    do) must not hand its runtime to the next."""
    yield
    if xfeat_runtime() != "torch":
        set_xfeat_runtime("torch")
