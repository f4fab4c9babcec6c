"""Import ``mujoco.mjx`` quietly: it prints "Failed to import warp" on CPU machines (harmless)."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
