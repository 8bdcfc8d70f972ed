"""Reading a user's JSON file with errors that name it.

`parse_json` is the one place JSON text is turned into values: text that is not JSON, not UTF-8, or
nested too deeply for the parser (a RecursionError) is one `InputError` naming the file. An integer too
large for a 64-bit float (a 400-digit or a 5000-digit one, past Python's int-digit limit) is read as
`TooLargeInteger`, an infinite float that says what it was: every reader refuses it as a number that is
not finite, naming its key, as it refuses `Infinity` or `1e400`.
"""

from __future__ import annotations

import json
from pathlib import Path

from polarface.errors import InputError

_FLOAT_DIGITS = 308  # an integer of at most this many digits fits a 64-bit float


class TooLargeInteger(float):
    """An integer of a JSON file too large for a float: infinite, its repr names its length."""

    def __new__(cls, digits: int, negative: bool = False) -> TooLargeInteger:
        self = super().__new__(cls, "-inf" if negative else "inf")
        self.digits = digits
        return self

    def __repr__(self) -> str:
        return f"an integer of {self.digits} digits"

    __str__ = __repr__


def _parse_int(text: str) -> int | float:
    digits = len(text.lstrip("-"))
    return int(text) if digits <= _FLOAT_DIGITS else TooLargeInteger(digits, text.startswith("-"))


def parse_json(path: str | Path, text: str):
    """The value of the JSON `text` read from `path`; InputError (naming `path`) if it cannot be parsed."""
    try:
        return json.loads(text, parse_int=_parse_int)
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON: {e}") from None
    except RecursionError:
        raise InputError(path, "JSON nested too deeply to be read", expected="a polarface JSON file") from None


def read_json(path: str | Path):
    """The JSON value in the file `path`; InputError if it cannot be read or parsed."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise InputError(path, f"not valid JSON: {e}") from None
    return parse_json(path, text)


def read_json_object(path: Path, what: str) -> dict:
    """The JSON object in `path`; InputError if the file is missing, not JSON, or not an object."""
    if not path.is_file():
        raise InputError(path, "file not found", expected=what)
    d = read_json(path)
    if not isinstance(d, dict):
        raise InputError(path, "is not a JSON object", expected=what)
    return d
