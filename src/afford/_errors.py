"""The few exceptions afford raises on bad input.

Every one subclasses a builtin, so callers can catch ``ValueError`` or
``FileNotFoundError`` as usual. The CLI prints these as one line on stderr and
exits with code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class AffordError(Exception):
    """Base class of the errors that describe bad input, not bugs."""


class InputError(AffordError, ValueError):
    """Input that exists but cannot be used: a bad value, a corrupt file.

    Parameters
    ----------
    message
        What is wrong and, where it helps, how to fix it.
    path
        The file the problem is in, if any; it is prefixed to the message.
    line
        1-based line (or record) number in ``path``, if known.
    """

    def __init__(self, message: str, *, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        self.reason = message
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(where + message)


class BadURLError(InputError):
    """A service URL (``--base-url``) that cannot be requested at all: no item's fault, so a crawl stops."""


class DataNotFoundError(AffordError, FileNotFoundError):
    """A file or folder the user named does not exist (or lacks a required part)."""

    def __init__(self, message: str, *, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class NetworkError(AffordError, ConnectionError):
    """An online service could not be reached or kept failing after retries."""


class AuthError(AffordError, PermissionError):
    """An online service rejected the credentials (the token itself is never printed)."""


class HTTPStatusError(AffordError, LookupError):
    """An online service answered a permanent HTTP error (404, 410, 400...): retrying will not help.

    Not a :class:`NetworkError`: the service is up and said no to this one
    request, so a crawl records the item as failed (``http_404``) and goes on.

    Parameters
    ----------
    message
        The one-line description (the URL in it carries no query string).
    status_code
        The HTTP status the service answered.
    """

    def __init__(self, message: str, *, status_code: int):
        self.status_code = status_code
        super().__init__(message)
