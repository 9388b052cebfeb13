"""Close names for a mistyped option or setting: the "did you mean" of the CLI."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


def _key(name: str) -> str:
    """`--actor-lr`, `actor-lr` and `actor_lr` all compare as `actor_lr`."""
    return name.lstrip("-").replace("-", "_").lower()


def close_names(typed: str, names: Iterable[str], n: int = 3) -> list[str]:
    """Up to `n` of `names` closest to `typed`, best first.

    First the names holding every word of `typed` (`lr` -> `actor_lr`, `critic_lr`)
    or starting with it (`eval` -> `eval_every`), then difflib's similar spellings
    (`hiden` -> `hidden`). Difflib alone ranks by shared letters, so for `--lr` it
    offers `--algo` before `--actor-lr`.
    """
    by_key = {_key(name): name for name in names}
    key = _key(typed)
    words = {w for w in key.split("_") if w}
    having = [
        name
        for k, name in by_key.items()
        if words and (words <= set(k.split("_")) or (len(key) > 1 and k.startswith(key)))
    ]
    similar = [by_key[k] for k in difflib.get_close_matches(key, list(by_key), n=n, cutoff=0.6)]
    return list(dict.fromkeys(having + similar))[:n]


def did_you_mean(typed: str, names: Iterable[str], otherwise: str = "") -> str:
    """The hint after a mistyped name: "did you mean a, b?" with its `close_names`, else
    `otherwise` (what to do instead, e.g. where the names are listed)."""
    close = close_names(typed, names)
    return f"did you mean {', '.join(close)}?" if close else otherwise
