import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

# tacimag.sim chooses MuJoCo's OpenGL platform; it must be imported before mujoco.
import tacimag.sim  # noqa: E402, F401


@pytest.fixture
def no_lpips_weights(tmp_path, monkeypatch):
    """A home without tacimag's weights folder: LPIPS is "not computed"."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.delenv("TACIMAG_WEIGHTS", raising=False)
    return tmp_path
