"""The result JSON layout (`memonav_jax.evaluate.record`): lossless, one line per episode record."""

import json

import pytest

from memonav_jax.evaluate import record

EPISODES = [{"episode_id": f"s{i:05d}", "success": float(i % 2), "spl": 0.1 * i,
             "actions": {"stop": 1, "forward": i}, "ended_by": "stop"} for i in range(5)]
RESULT = {"checkpoint": "runs/x", "commit": None, "config": {"env": {"panorama": {"height": 64}}, "empty": {}},
          "fractions": [0.0, 0.5], "datasets": {"val": {"summary": {"sr": 0.4}, "episodes": EPISODES}},
          "no_episodes": []}


def test_layout_is_lossless():
    assert json.loads(record.dumps(RESULT)) == RESULT
    for value in (0, 1.5, "x", None, [], {}, [1, [2, 3]], [{"a": 1}, {}]):
        assert json.loads(record.dumps(value)) == value


def test_one_line_per_episode_and_smaller_than_indented():
    text = record.dumps(RESULT)
    episode_lines = [line for line in text.splitlines() if '"episode_id"' in line]
    assert len(episode_lines) == len(EPISODES)
    assert all(json.loads(line.strip().rstrip(",")) == e for line, e in zip(episode_lines, EPISODES))
    assert '\n   "panorama": {\n    "height": 64' in text, "objects stay indented by one space per level"
    assert len(text) < 0.8 * len(json.dumps(RESULT, indent=1))


def test_write_makes_the_folder(tmp_path):
    path = tmp_path / "deep" / "result.json"
    record.write(path, RESULT)
    assert json.loads(path.read_text()) == RESULT


@pytest.mark.parametrize("key", [1, 2.5])
def test_non_string_keys_become_strings_as_json_does(key):
    assert json.loads(record.dumps({key: 1})) == json.loads(json.dumps({key: 1}))
