"""The suite's file order for xdist (tests/conftest.py, tests/helpers.py): the longest files first, all of them real."""

from pathlib import Path

from tests.helpers import LONGEST_FIRST

REPO = Path(__file__).resolve().parents[2]


def test_every_file_named_longest_first_exists_once():
    assert len(set(LONGEST_FIRST)) == len(LONGEST_FIRST)
    missing = [path for path in LONGEST_FIRST if not (REPO / path).is_file()]
    assert not missing, f"tests/conftest.py LONGEST_FIRST names files that are gone: {missing}"


def test_the_collection_starts_with_the_longest_files(request):
    files = list(dict.fromkeys(item.nodeid.split("::")[0] for item in request.session.items))
    named = [path for path in LONGEST_FIRST if path in files]  # a run of some files holds some of them
    assert files[:len(named)] == named
