"""Words for messages: counts with the right plural ("1 cell", "2 cells", "1 retry", "0 retries")."""

from __future__ import annotations

__all__ = ["plural"]


def plural(count: int, word: str, many: str | None = None) -> str:
    """``count`` and ``word``, the plural when ``count`` is not 1: a consonant + y becomes -ies
    ("retry": "retries"), anything else gains an s ("UAV": "UAVs"); ``many`` gives an irregular one.
    ``count`` is printed as given (an int with ``:,`` is the caller's: ``plural(n, "cell")``)."""
    if count == 1:
        return f"{count} {word}"
    if many is None:
        many = word[:-1] + "ies" if len(word) > 1 and word[-1] == "y" and word[-2] not in "aeiou" else word + "s"
    return f"{count} {many}"
