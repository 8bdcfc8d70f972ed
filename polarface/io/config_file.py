"""RUN_DIR/config.json read back (`polarface reconstruct --resume`, `batch`): a file that is not JSON,
or holds a key or value this version cannot take, is one InputError naming the file and the key."""

from __future__ import annotations

from pathlib import Path

from polarface.config import BadConfigValue, FitConfig, UnknownConfigKey
from polarface.errors import InputError
from polarface.io.json_file import parse_json

EXPECTED = "a config.json written by polarface reconstruct"


def read_config(path: str | Path) -> FitConfig:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot be read as JSON ({e})", expected=EXPECTED) from None
    d = parse_json(path, text)
    if not isinstance(d, dict):
        raise InputError(path, "is not a JSON object", expected=EXPECTED)
    try:
        return FitConfig.from_json(d)
    except KeyError as e:
        raise InputError(path, "missing", key=str(e.args[0]), expected=EXPECTED) from None
    except UnknownConfigKey as e:
        raise InputError(path, str(e), key=e.key, expected=EXPECTED) from None
    except BadConfigValue as e:
        raise InputError(path, str(e), key=e.key, expected=e.expected) from None
    except (TypeError, ValueError, AttributeError) as e:
        raise InputError(path, str(e), expected=EXPECTED) from None
