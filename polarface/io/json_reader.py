"""Typed values out of a JSON object read from a file, with errors that name the file and the key's path.

The readers of the project's own JSON files (`run_metrics`: metrics.json, `eval_scores`: the
evaluation report) take their values through a `JsonReader`: `get(key, kind)` returns the value if it
is of that kind (INT, FLOAT, BOOL, STR, LIST, DICT) and raises `InputError(file, ..., key="a.b[2].c",
expected=kind)` otherwise: one line naming the file, the key and what was expected.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from polarface.errors import InputError

INT, FLOAT, BOOL, STR, LIST, DICT = "an integer", "a number", "true or false", "a string", "a list", "an object"


def is_number(v: Any) -> bool:
    """An int or float that is not a bool (JSON true/false read as Python bools)."""
    return isinstance(v, int | float) and not isinstance(v, bool)


class JsonReader:
    """Takes typed values out of one JSON object; errors name the file and the key's path (`where`)."""

    def __init__(self, d: Any, path: str | Path, where: str) -> None:
        self.path, self.where = path, where
        if not isinstance(d, dict):
            raise InputError(path, "is not a JSON object", key=where or None, expected="an object")
        self.d = d

    def key(self, k: str) -> str:
        """The path of key `k` of this object, as errors name it."""
        return f"{self.where}.{k}" if self.where else k

    def get(self, k: str, kind: str, *, optional: bool = False, nullable: bool = False):
        """The value of key `k`, of `kind`. optional: missing or null reads as None; nullable: the key must
        be there, null reads as None."""
        if k not in self.d or (optional and self.d[k] is None):
            if optional:
                return None
            raise InputError(self.path, "missing", key=self.key(k), expected=f"{kind} or null" if nullable else kind)
        v = self.d[k]
        if v is None and nullable:
            return None
        ok = {INT: isinstance(v, int) and not isinstance(v, bool), FLOAT: is_number(v),
              BOOL: isinstance(v, bool), STR: isinstance(v, str),
              LIST: isinstance(v, list), DICT: isinstance(v, dict)}[kind]
        if not ok:
            raise InputError(self.path, f"is {type(v).__name__} {v!r:.40}", key=self.key(k),
                             expected=f"{kind} or null" if nullable else kind)
        return v

    def numbers(self, k: str, *, optional: bool = False) -> list | None:
        v = self.get(k, LIST, optional=optional)
        if v is not None and not all(is_number(x) for x in v):
            raise InputError(self.path, "holds something other than numbers", key=self.key(k),
                             expected="a list of numbers")
        return v

    def strings(self, k: str, *, optional: bool = False) -> list | None:
        v = self.get(k, LIST, optional=optional)
        if v is not None and not all(isinstance(x, str) for x in v):
            raise InputError(self.path, "holds something other than strings", key=self.key(k),
                             expected="a list of strings")
        return v

    def sub(self, k: str) -> JsonReader:
        """A reader of the object at key `k` (which must be there)."""
        return JsonReader(self.d[k], self.path, self.key(k))

    def items(self, k: str) -> list[JsonReader]:
        """A reader for each object of the list at key `k` (required)."""
        return [JsonReader(x, self.path, f"{self.key(k)}[{i}]") for i, x in enumerate(self.get(k, LIST))]
