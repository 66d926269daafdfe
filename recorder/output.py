"""Writing the reports and pictures the recorder tools produce, with a sentence instead of a traceback."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from coplanar.shared.errors import UserError


@contextmanager
def writing(path: Path, what: str) -> Iterator[None]:
    """Turn an OSError raised while writing `what` to `path` into one UserError sentence with the fix."""
    try:
        yield
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise UserError(f"cannot write the {what} {path} ({reason}); pick a path in an existing, writable folder") \
            from None
