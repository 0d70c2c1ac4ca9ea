"""Durations (s) as counts of analysis steps, settled the same way for every trial of one rate.

A trial's analysis step ``dt`` is its measured median time step, so trials recorded at one
nominal rate have steps that differ in their last digits (0.019999999999999574 s or
0.020000000000000018 s at "50 Hz"). A duration that is a whole or half number of steps at that
rate (0.25 s at 50 Hz is 12.5 steps, 0.1 s at 25 Hz is 2.5) must not be settled by those
digits: ``round`` would give 12 for one trial and 13 for the next, so trials of one rate would
be analysed with different settings, and a length bucket would compile its programs twice.
Both functions here treat a value within :data:`TIE_STEPS` of a tie or of an integer as the
tie or the integer. Window half-widths and strides round ties up (27-sample windows at 50 Hz);
the minimum duration's sub-state chains round them down (12 sub-states a state for 0.25 s at
50 Hz, the 48-state chain); pooling margins count the whole steps within them.
"""

from __future__ import annotations

import math

#: a count of steps this close (in steps) to a tie or an integer is taken as exactly there
TIE_STEPS = 0.01


def nearest_steps(seconds: float, dt: float, ties_up: bool = True) -> int:
    """``seconds / dt`` rounded to the nearest integer, ties (within :data:`TIE_STEPS`) up, or
    down with ``ties_up=False``.

    **Returns:** the number of steps of ``dt`` (s) nearest to ``seconds`` (s).
    """
    x = seconds / dt
    return int(math.floor(x + 0.5 + TIE_STEPS)) if ties_up else int(math.ceil(x - 0.5 - TIE_STEPS))


def steps_within(seconds: float, dt: float) -> int:
    """Whole steps of ``dt`` (s) within ``seconds`` (s): ``floor(seconds / dt)``, a value within
    :data:`TIE_STEPS` below an integer counted as that integer.

    **Returns:** how many samples after (or before) a given one lie at most ``seconds`` from it.
    """
    return int(math.floor(seconds / dt + TIE_STEPS))
