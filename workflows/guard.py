"""Failures that flow through a dataset's graph instead of stopping the cohort.

A task wrapped by :func:`guarded` (or :class:`Guarded`) returns a :class:`Failure` instead of
raising, and returns the first Failure found anywhere in its inputs (nested lists, tuples,
sets and dict values) without running, so the record that reaches the end of the graph names
the stage that really failed, with its message and traceback.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

__all__ = ["Failure", "Guarded", "guarded", "find_failure", "one_line"]


@dataclass(frozen=True)
class Failure:
    """A failed stage of one dataset.

    Attributes
    ----------
    stage : str
        ``mesh``, ``split``, ``curvature``, ``merge``, ``candidates``, ``write``, ...
    error : str
        ``"ExceptionType: first line of the message"``.
    detail : str
        The traceback of the original exception.
    where : str
        Which task of the stage, e.g. ``"kernel, chunk 3 of 16"`` ('' if the stage has one).
    """

    stage: str
    error: str
    detail: str = ""
    where: str = ""

    @property
    def label(self) -> str:
        """The stage and, if any, the task within it: ``curvature (kernel, chunk 3 of 16)``."""
        return f"{self.stage} ({self.where})" if self.where else self.stage


def one_line(exc: BaseException) -> str:
    """``"ExceptionType: first line of the message"``."""
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"


def find_failure(obj: Any, _depth: int = 0) -> Failure | None:
    """The first :class:`Failure` in ``obj`` or anywhere inside its containers, else None.

    Lists, tuples, sets and dict values (and keys) are searched recursively; numpy arrays and
    other objects are leaves.
    """
    if isinstance(obj, Failure):
        return obj
    if _depth > 50:  # a cyclic or absurdly deep structure: not ours
        return None
    if isinstance(obj, dict):
        items = list(obj.keys()) + list(obj.values())
    elif isinstance(obj, (list, tuple, set, frozenset)):
        items = list(obj)
    else:
        return None
    for o in items:
        f = find_failure(o, _depth + 1)
        if f is not None:
            return f
    return None


@dataclass(frozen=True)
class Guarded:
    """A task function run so that an exception becomes a :class:`Failure`.

    Picklable (a module-level function, two strings and a number), so distributed workers
    receive it by reference. :meth:`at` names the task within its stage; :meth:`within` bounds
    its run time.
    """

    fn: Callable[..., Any]
    stage: str
    where: str = ""
    timeout: float | None = None

    def at(self, where: str) -> Guarded:
        """The same task, labelled ``where`` in its Failure (e.g. ``"kernel, chunk 3 of 16"``)."""
        return replace(self, where=where)

    def within(self, seconds: float | None) -> Guarded:
        """The same task, returning a Failure if it has not finished after ``seconds``."""
        if seconds is not None and not seconds > 0:
            raise ValueError(f"task timeout must be a positive number of seconds, got {seconds!r}")
        return replace(self, timeout=None if seconds is None else float(seconds))

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        f = find_failure((args, kwargs))
        if f is not None:
            return f
        if self.timeout is None:
            return self._run(args, kwargs)
        # Python cannot stop a running thread: a task past its time is abandoned (a daemon
        # thread that finishes or dies with the worker) and its dataset fails, so nothing waits
        # for it; the worker's other tasks go on
        box: list = []
        runner = threading.Thread(
            target=lambda: box.append(self._run(args, kwargs)), name=f"ctc-cad-{self.stage}", daemon=True
        )
        runner.start()
        runner.join(self.timeout)
        if box:
            return box[0]
        what = f"{self.stage} ({self.where})" if self.where else self.stage
        return Failure(
            self.stage,
            f"TimeoutError: {what} did not finish within {self.timeout:g} s (ctc_cad.task-timeout)",
            "",
            self.where,
        )

    def _run(self, args: tuple, kwargs: dict) -> Any:
        try:
            return self.fn(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - isolate the dataset, record the error
            # the innermost frames (where it was raised) are the informative ones
            return Failure(self.stage, one_line(exc), traceback.format_exc(limit=-20), self.where)

    @property
    def __name__(self) -> str:  # dask names tasks after the function
        return getattr(self.fn, "__name__", "task")


def guarded(stage: str) -> Callable[[Callable[..., Any]], Guarded]:
    """Decorator form of :class:`Guarded`. Apply it to a private module-level function and bind
    the result to another name, so pickling finds the undecorated function by its name."""

    def deco(fn: Callable[..., Any]) -> Guarded:
        return Guarded(fn, stage)

    return deco
