"""Jitted batch evaluation of episode datasets (`batch.py`), how the agent spends its steps
(`behaviour.py`), per-step recordings (`trajectory.py`)
and the `python -m memonav_jax.evaluate` CLI (`cli.py`)."""
