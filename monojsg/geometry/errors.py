"""Errors raised for bad input files. They always name the file (and line when there is one)."""

from __future__ import annotations

from pathlib import Path


class DataFormatError(ValueError):
    """A data file is malformed.

    ``str(err)`` reads ``path:line: message`` (or ``path: message``) so that a user sees at once
    which file to fix. ``path`` and ``line`` are kept as attributes for callers that record
    skipped frames in a manifest.
    """

    def __init__(self, path: str | Path | None, message: str, line: int | None = None) -> None:
        self.path = None if path is None else str(path)
        self.line = line
        self.message = message
        where = self.path or "<input>"
        if line is not None:
            where = f"{where}:{line}"
        super().__init__(f"{where}: {message}")


def read_text_file(path: str | Path, what: str) -> tuple[Path, str]:
    """``(Path, text)`` of a text input file; a missing or undecodable file raises
    :class:`DataFormatError` (``"<what> file not found"`` / ``"<what> file is not text"``)."""
    p = Path(path)
    try:
        return p, p.read_text()
    except FileNotFoundError:
        raise DataFormatError(p, f"{what} file not found") from None
    except UnicodeDecodeError:
        raise DataFormatError(p, f"{what} file is not text") from None
