"""Shared pieces of the trial readers: the error type and the truth file."""

from __future__ import annotations

from pathlib import Path

from ..io import TrialError, _read_json, truth_path_for

__all__ = ["ReaderError", "read_truth"]


class ReaderError(TrialError):
    """Bad input file or reader option; the message names the file, column/topic and problem.

    A :class:`contactjax.io.TrialError`, so code handling bad trials handles it too.
    """


def read_truth(path: Path, src: str) -> dict | None:
    """``<stem>.truth.json`` beside ``path`` as a dict, or ``None`` when absent."""
    tp = truth_path_for(path)
    if not tp.exists():
        return None

    def _terr(message: str) -> TrialError:
        return TrialError(f"{message} (truth file of {src}, key 'truth')")

    return _read_json(tp, _terr)
