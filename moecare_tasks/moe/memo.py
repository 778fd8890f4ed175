"""A memo of a function of arrays kept by the arguments' identity: for work that depends only
on index arrays or matrices the solver's terms hand over unchanged from call to call."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import Any


class IdentityMemo:
    """``fn``'s results for the last ``kept`` argument tuples, found by the arguments'
    identity (not their values). The arguments are held, so their ids stay theirs while
    their result is kept; callers must not change them in place."""

    def __init__(self, fn: Callable[..., Any], kept: int = 16):
        self.fn, self.kept = fn, kept
        self._found: OrderedDict[tuple[int, ...], tuple[tuple, Any]] = OrderedDict()

    def __call__(self, *args: Any) -> Any:
        key = tuple(id(a) for a in args)
        hit = self._found.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], args, strict=True)):
            self._found.move_to_end(key)
            return hit[1]
        result = self.fn(*args)
        self._found[key] = (args, result)
        while len(self._found) > self.kept:
            self._found.popitem(last=False)
        return result
