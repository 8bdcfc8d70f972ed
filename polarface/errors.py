"""The one error type for bad user input: it names the file, the key/frame and what was expected."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad input given by a user (a capture, a run directory, a render request, an image, a mesh).

    The message always names the file; where known also the frame index and the key, and what was
    expected. The CLI prints it without a stack trace.
    """

    def __init__(
        self,
        file: str | Path,
        message: str,
        *,
        key: str | None = None,
        frame: int | None = None,
        expected: str | None = None,
    ) -> None:
        self.file = str(file)
        self.detail = message
        self.key = key
        self.frame = frame
        self.expected = expected
        where = self.file
        if frame is not None:
            where += f", frame {frame}"
        if key is not None:
            where += f", key '{key}'"
        text = f"{where}: {message}"
        if expected is not None:
            text += f" (expected {expected})"
        super().__init__(text)


class OutputError(OSError):
    """A file could not be written (full disk, no permission, ...): names the path and what to do.
    The CLI prints it as one line, like `InputError`."""

    def __init__(self, file: str | Path, message: str) -> None:
        self.file = str(file)
        self.detail = message
        super().__init__(f"{self.file}: {message}")

    def __str__(self) -> str:
        return f"{self.file}: {self.detail}"


def require_optional(module: str, extra: str, purpose: str, *, package: str | None = None,
                     install: str | None = None):
    """Import the optional dependency ``module`` for ``purpose`` (e.g. "polarface export --format usd"), or
    raise one InputError naming the package and how to install it, e.g. "polarface export --format usd:
    needs usd-core (module pxr), which is not installed: pip install 'polarface[export]'".
    ``package``: the distribution's name where it differs from the module's; ``install``: the command
    where an extra cannot install it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        name = package or module
        what = name if name == module else f"{name} (module {module})"
        missing = (e.name or module).split(".")[0]
        why = "is not installed" if missing == module.split(".")[0] else f"needs {missing}, which is not installed"
        how = install or f"pip install 'polarface[{extra}]'"
        raise InputError(purpose, f"needs {what}, which {why}: {how}") from None
