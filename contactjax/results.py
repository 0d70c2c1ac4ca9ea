"""Result of analysing one trial, and its JSON form (the public result contract)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import write_json_atomic


#: values `_jsonable` keeps as they are (exact types; floats may be NaN, so not among them)
_AS_IS = frozenset({int, bool, str, type(None)})


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [v if type(v) in _AS_IS else _jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        if x.dtype.kind in "iub":
            return x.tolist()  # plain ints and bools at any depth
        if x.dtype.kind == "f":
            ok = np.isfinite(x)
            if ok.all():
                return x.tolist()
            o = x.astype(object)  # Python floats, the non-finite ones replaced by None
            o[~ok] = None
            return o.tolist()
        return _jsonable(x.tolist())
    if type(x) is float:
        return x if math.isfinite(x) else None
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


@dataclass
class Result:
    """Segmentation and geometry of one trial.

    - `states`: (T,) ints 1..4 per original sample (1 free, 2 face, 3 tilted entry, 4 inserted).
    - `properties`: ``peg_radius``, ``peg_length``, ``hole_radius`` (m), ``hole_center``
      (3,) m, ``hole_axis`` (3,) unit outward normal of the face (the hole runs along ``-hole_axis``).
    - `uncertainties`: 1-sigma standard deviations from the Gauss–Newton covariance (same units;
      ``hole_axis_deg`` in degrees).
    - `passes`: per-pass segmentations per original sample (``hmm1``: 2 = face, 0 = other).
    - `diagnostics`: per-analysis-sample residual traces, window RMS and condition numbers, noise scale.
    """

    name: str
    states: np.ndarray
    properties: dict
    uncertainties: dict
    passes: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    def to_dict(self, diagnostics: bool = True) -> dict:
        """JSON-ready dict following the result contract (NaN/inf become ``null``)."""
        d = {
            "name": self.name,
            "states": [int(s) for s in self.states],
            "properties": self.properties,
            "uncertainties": self.uncertainties,
            "passes": self.passes,
            "config": self.config,
            "timings": self.timings,
        }
        if diagnostics:
            d["diagnostics"] = self.diagnostics
        return _jsonable(d)

    def to_json(self, diagnostics: bool = True) -> str:
        return json.dumps(self.to_dict(diagnostics))

    def save(self, path) -> Path:
        """Write the result JSON atomically (temp file + rename)."""
        path = Path(path)
        write_json_atomic(path, self.to_dict())
        return path
