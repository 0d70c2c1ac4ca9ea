"""Built-in contact models in the task-file model interface (see ``docs/tasks.md``).

A contact model is a small class with

- ``params``: tuple of parameter names (shared by name between models of one task);
- ``init`` / ``bounds``: dicts of initial guesses and plausible (lo, hi) ranges (SI units);
- ``gap(self, params, p, rot)``: signed gap(s) in metres for one pose sample, in
  ``jax.numpy`` (``params`` is a dict name -> scalar, ``p`` (3,) m, ``rot`` (3, 3)
  tool-to-world); positive = clearance, negative = penetration, 0 = in contact;
- optionally ``residuals_per_sample`` (length of the gap vector, default 1) and
  ``derived(self, params) -> dict`` of extra properties (vectors) for the result.

The three peg-in-hole contacts share one plane chart: the face normal is
``normalize(n0 + plane_beta1 e1 + plane_beta2 e2)`` around the reference normal
``n0`` (option ``normal``, default +z) with ``(e1, e2)`` its tangent basis, and the
face is ``n . x = plane_offset``. The hole centre is the point of the face whose
coordinates along ``(e1, e2)`` are ``(hole_cu, hole_cv)``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import contacts
from ..geometry import normal_from_angles, tangent_basis

PLANE = ("plane_beta1", "plane_beta2", "plane_offset")
INIT = {
    "plane_beta1": 0.0, "plane_beta2": 0.0, "plane_offset": 0.0,
    "peg_radius": 0.005, "peg_length": 0.1,
    "hole_cu": 0.0, "hole_cv": 0.0, "hole_radius": 0.00515,
}
BOUNDS = {
    "plane_beta1": (-1.0, 1.0), "plane_beta2": (-1.0, 1.0), "plane_offset": (-10.0, 10.0),
    "peg_radius": (5e-4, 0.05), "peg_length": (5e-3, 1.0),
    "hole_cu": (-10.0, 10.0), "hole_cv": (-10.0, 10.0), "hole_radius": (5e-4, 0.06),
}


class PlaneChart:
    """Common base: the reference normal ``n0`` of the plane chart (option ``normal``)."""

    def __init__(self, normal=(0.0, 0.0, 1.0)):
        n = np.asarray(normal, float).reshape(3)
        if not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
            raise ValueError(f"normal must be a nonzero 3-vector, got {normal!r}")
        self.n0 = n / np.linalg.norm(n)
        self.init = {k: INIT[k] for k in self.params}
        self.bounds = {k: BOUNDS[k] for k in self.params}

    def normal(self, params):
        """Unit face normal from the chart coordinates."""
        return normal_from_angles(jnp.stack([params["plane_beta1"], params["plane_beta2"]]), jnp.asarray(self.n0))

    def hole_centre(self, params):
        """Hole centre (3,) m on the face plane."""
        n = self.normal(params)
        e1, e2 = tangent_basis(jnp.asarray(self.n0))
        x0 = params["hole_cu"] * e1 + params["hole_cv"] * e2
        return x0 + (params["plane_offset"] - jnp.dot(n, x0)) * n


class RimOnPlane(PlaneChart):
    """Peg-in-hole state 2 (face): the lowest bottom-rim point on the face plane (closed form)."""

    params = (*PLANE, "peg_radius", "peg_length")

    def gap(self, params, p, rot):
        n = self.normal(params)
        return contacts.face_gap(p, rot, n, params["plane_offset"], params["peg_radius"], params["peg_length"])

    def derived(self, params):
        return {"hole_axis": self.normal(params)}


class RimOnWall(PlaneChart):
    """Peg-in-hole state 3 (tilted entry): the leaning rim point on the hole wall (closed form)."""

    params = (*PLANE, "peg_radius", "peg_length", "hole_cu", "hole_cv", "hole_radius")

    def gap(self, params, p, rot):
        n = self.normal(params)
        c = self.hole_centre(params)
        return contacts.wall_gap(p, rot, n, c, params["peg_radius"], params["peg_length"], params["hole_radius"])

    def derived(self, params):
        return {"hole_center": self.hole_centre(params)}


class BottomInHole(PlaneChart):
    """Peg-in-hole state 4 (inserted): the bottom-face centre on the hole axis (2 residuals,
    its lateral offset along ``e1, e2``; the clearance shows as residual spread)."""

    params = (*PLANE, "peg_length", "hole_cu", "hole_cv")
    residuals_per_sample = 2

    def gap(self, params, p, rot):
        n = self.normal(params)
        c = self.hole_centre(params)
        lat = contacts.lateral(contacts.bottom_centre(p, rot, params["peg_length"]), n, c)
        e1, e2 = tangent_basis(n)
        return jnp.stack([lat @ e1, lat @ e2])

    def derived(self, params):
        return {"hole_center": self.hole_centre(params)}
