"""Errors meant for people, not tracebacks.

Every bad input the evaluations can meet (a missing VOC tree, a catalog without labels, an encoder spec that
names nothing) raises :class:`EvalInputError` with one line that names the path or value, says what was
expected and what to do. The CLI prints that line and exits with status 2; anything else is a bug and keeps its
traceback.
"""

from __future__ import annotations

from slotmim_core.errors import UserError


class EvalInputError(UserError, ValueError):
    """A user-facing input problem; the message is one line, complete on its own."""
