"""Shared by the fuzz targets: the repository on sys.path, the seeded corpus, and atheris (imported
lazily, so the targets' ``one_input`` functions run without it: tests/hostile/test_fuzz_targets.py)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "fuzz" / "corpus"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def one_line(exc: BaseException, root: type) -> None:
    """The contract of every loader: only the package's own error, with a one-line message."""
    if not isinstance(exc, root):
        raise exc
    text = str(exc)
    if not text or "\n" in text:
        raise AssertionError(f"{type(exc).__name__} message is not one line: {text!r}")


def main(name: str, load: Callable[[], Callable[[bytes], None]], include: tuple[str, ...] = ()) -> None:
    """``python fuzz/fuzz_NAME.py [libFuzzer / atheris flags]``: fuzz with atheris from the seeded
    corpus fuzz/corpus/NAME (made by fuzz/make_corpus.py when missing). ``load`` imports the
    project's modules and returns one_input; it runs inside atheris.instrument_imports(), so the
    project code is coverage-instrumented (and the libraries named in ``include``)."""
    try:
        import atheris
    except ImportError:
        sys.exit("atheris is not installed: pip install -e '.[fuzz]' (a manylinux wheel; building it needs clang)")
    corpus = CORPUS / name
    if not corpus.is_dir() or not any(corpus.iterdir()):
        from fuzz.make_corpus import write_corpus

        write_corpus(CORPUS)
    argv = list(sys.argv)
    if not any(not a.startswith("-") for a in argv[1:]):
        argv.append(str(corpus))  # libFuzzer reads (and adds to) the corpus directories given
    if not any(a.startswith("-seed=") for a in argv[1:]):
        argv.append("-seed=1")
    os.environ.setdefault("MPLBACKEND", "Agg")
    with atheris.instrument_imports(include=["mission_io", "planner", "sim_vehicle", *include]):
        one_input = load()
    atheris.Setup(argv, one_input)
    atheris.Fuzz()
