"""Imports `mujoco.mjx` without the print it makes when the optional Warp backend is absent.

Every module of this package takes `mjx` from here: ``from memonav_jax.env.mjx_import import mjx``.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
