"""The acting layer: the env<->agent glue shared by training, evaluation and export.

`actor.py` (acting, rollouts, expert segments, the replay), `goal_cache.py` (goal embeddings once
per goal), `restore.py` (a trained policy read back from a run).
"""
