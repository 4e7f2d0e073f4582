import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

# tacimag.sim chooses MuJoCo's OpenGL platform; it must be imported before mujoco.
import tacimag.sim  # noqa: E402, F401
