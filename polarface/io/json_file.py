"""Reading a user's JSON file with errors that name it."""

from __future__ import annotations

import json
from pathlib import Path

from polarface.errors import InputError


def read_json_object(path: Path, what: str) -> dict:
    """The JSON object in `path`; InputError if the file is missing, not JSON, or not an object."""
    if not path.is_file():
        raise InputError(path, "file not found", expected=what)
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise InputError(path, "is not a JSON object", expected=what)
    return d
