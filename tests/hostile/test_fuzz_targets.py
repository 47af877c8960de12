"""The atheris targets in fuzz/ run without atheris: each one_input over its seeded corpus (a few
hundred real frames, conversations, maps and configs), so a target that rots fails here."""

from __future__ import annotations

import importlib

import pytest

from fuzz.make_corpus import write_corpus


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    counts = write_corpus(root)
    assert all(n > 0 for n in counts.values()), counts
    return root


@pytest.mark.parametrize("name", ["frames", "mission", "map", "config"])
def test_a_fuzz_target_takes_its_whole_seed_corpus(corpus, name):
    one_input = importlib.import_module(f"fuzz.fuzz_{name}").load()
    seeds = sorted(corpus.joinpath(name).iterdir())
    for path in seeds:
        data = path.read_bytes()
        one_input(data)
        one_input(data[: len(data) // 2])  # and cut in half
        one_input(bytes([data[0] ^ 1]) + data[1:] if data else b"")  # the other mode / kind
