"""Text helpers shared by the ASF, AMC and BVH readers: lines of a file and checked numbers.

Every problem raises :class:`~jaxskel.errors.ParseError` naming the file and, where known, the line.
"""

from __future__ import annotations

import math
from pathlib import Path

from jaxskel.errors import ParseError

# A float as the ASF ``limits`` write it: decimal, exponent, or (signed) inf.
FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?inf"


def read_lines(path: str | Path) -> list[str]:
    """Lines of a text file without their line endings (CRLF, LF or CR)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ParseError(path, f"cannot read file ({exc.strerror or exc})") from None
    text = data.decode("utf-8", errors="replace")
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def floats(path, tokens, count, what, line) -> tuple[float, ...]:
    """The first ``count`` of ``tokens`` as finite floats; ``what`` and ``line`` name them in errors."""
    if len(tokens) < count:
        raise ParseError(path, f"{what}: expected {count} numbers, got {len(tokens)} ({' '.join(tokens)!r})", line)
    try:
        values = tuple(float(t) for t in tokens[:count])
    except ValueError:
        raise ParseError(path, f"{what}: expected {count} numbers, got {' '.join(tokens[:count])!r}", line) from None
    if not all(math.isfinite(v) for v in values):
        raise ParseError(path, f"{what}: expected finite numbers, got {' '.join(tokens[:count])!r}", line)
    return values


def is_count(token: str) -> bool:
    """Whether ``token`` is a non-negative integer in ASCII digits (``str.isdigit`` also takes '²')."""
    return token.isascii() and token.isdigit()
