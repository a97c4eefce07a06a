"""The text layout of result JSON files: indented objects, one line per record of a list of records.

Evaluation results hold one small object per episode: a 1000-episode file with every field
indented is ≈ 0.5 MB; with one compact line per episode it is 30 % smaller, and it still diffs and
greps by episode.  `json.loads(dumps(v)) == v` for every JSON value v.
"""

from __future__ import annotations

import json
from pathlib import Path


def dumps(value, level: int = 0) -> str:
    """JSON text of `value`: objects indented by one space per level; a list of objects with one
    compact object per line; any other list, and every scalar, on one line."""
    pad, inner = " " * level, " " * (level + 1)
    if isinstance(value, dict) and value:
        fields = (f"{inner}{json.dumps(str(key))}: {dumps(item, level + 1)}" for key, item in value.items())
        return "{\n" + ",\n".join(fields) + "\n" + pad + "}"
    if isinstance(value, (list, tuple)) and value and all(isinstance(item, dict) for item in value):
        return "[\n" + ",\n".join(inner + json.dumps(item, separators=(",", ":")) for item in value) + "\n" + pad + "]"
    return json.dumps(value)


def write(path: str | Path, value) -> None:
    """Writes `value` as `dumps` lays it out, creating the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps(value) + "\n")
