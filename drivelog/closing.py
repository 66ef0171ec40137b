"""``with`` support for drivelog's resources: a class with ``close()`` inherits :class:`Closing` and is a
context manager whose exit closes it (exceptions propagate)."""

from __future__ import annotations

from types import TracebackType
from typing import Self


class Closing:
    """Mixin: ``__enter__`` returns the object, ``__exit__`` calls :meth:`close` (and never swallows an error).
    A subclass defines ``close``; the base one releases nothing."""

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
