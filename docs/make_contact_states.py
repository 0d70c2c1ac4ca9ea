"""Draw docs/contact_states.png: the four contact states of the peg-in-hole task.

Cross-sections through the hole axis, to scale with a peg radius of 5 mm, a hole
radius of 5.2 mm and a peg length of 40 mm (the tool frame is at the peg's top).
Run: ``python docs/make_contact_states.py``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

R, RH, L, DEPTH, W = 5.0, 5.2, 40.0, 25.0, 30.0  # mm


def block(ax):
    kw = dict(facecolor="#c9c9c9", edgecolor="k", lw=1.2)
    ax.add_patch(Polygon([(-W, 0), (-RH, 0), (-RH, -DEPTH), (-W, -DEPTH)], closed=True, **kw))
    ax.add_patch(Polygon([(RH, 0), (W, 0), (W, -DEPTH), (RH, -DEPTH)], closed=True, **kw))
    ax.add_patch(Polygon([(-RH, -DEPTH), (RH, -DEPTH), (RH, -DEPTH - 4), (-RH, -DEPTH - 4)], closed=True, **kw))


def peg(ax, bottom_centre, tilt_deg, label_point=None):
    """Peg as a rectangle: bottom-face centre ``b`` (mm), axis tilted by ``tilt_deg`` about y."""
    th = np.radians(tilt_deg)
    a = np.array([np.sin(th), np.cos(th)])  # from the bottom face up to the tool
    u = np.array([a[1], -a[0]])  # across the peg
    b = np.asarray(bottom_centre, float)
    pts = [b - R * u, b + R * u, b + R * u + L * a, b - R * u + L * a]
    ax.add_patch(Polygon(pts, closed=True, facecolor="#6fa8dc", edgecolor="k", lw=1.2, alpha=0.95))
    top = b + L * a
    # the tool frame sits on the peg's top; its +z axis points down the peg to the bottom face
    ax.annotate("", top - 12 * a, top, arrowprops=dict(arrowstyle="->", lw=1.4, color="k"))
    ax.plot(*top, "ks", ms=4)
    ax.text(*(top + np.array([2.0, 1.0])), "tool frame, +z down the peg", fontsize=7)
    if label_point is not None:
        ax.plot(*label_point, "o", color="#cc0000", ms=5, zorder=5)


def main(out: Path = Path(__file__).with_name("contact_states.png")) -> Path:
    fig, axes = plt.subplots(1, 4, figsize=(12, 4.2))
    # 1 free: above the face
    # 2 face: tilted, lowest rim point on the face beside the hole
    # 3 tilted entry: one rim point below the face, bearing on the wall
    # 4 inserted: axis aligned, bottom face inside the hole
    tilt2 = 12.0
    th2 = np.radians(tilt2)
    b2 = np.array([-14.0, R * np.sin(th2)])
    low2 = b2 + R * np.array([np.cos(th2), -np.sin(th2)])  # the lowest rim point
    tilt3 = 10.0
    th3 = np.radians(tilt3)
    u3 = np.array([np.cos(th3), -np.sin(th3)])
    # the rim point on the lean side touches the wall x = -RH below the face
    rim3 = np.array([-RH, -2.0])
    b3 = rim3 + R * u3
    cases = [
        ("1  free", dict(bottom_centre=(-4.0, 12.0), tilt_deg=8.0), None),
        ("2  face", dict(bottom_centre=tuple(b2), tilt_deg=tilt2), low2),
        ("3  tilted entry", dict(bottom_centre=tuple(b3), tilt_deg=tilt3), rim3),
        ("4  inserted", dict(bottom_centre=(0.1, -14.0), tilt_deg=0.3), None),
    ]
    for ax, (title, kw, contact) in zip(axes, cases):
        block(ax)
        peg(ax, label_point=contact, **kw)
        ax.set_xlim(-W, W)
        ax.set_ylim(-DEPTH - 5, 62)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=11)
        ax.axis("off")
    axes[1].text(-29, -8, "face\n(plane n·x = d)", fontsize=7)
    axes[2].text(-29, -8, "wall of the hole\n(radius Rh)", fontsize=7)
    axes[3].text(-29, -8, "axis within\nthe clearance", fontsize=7)
    fig.text(0.5, 0.02, "red dot: the contact point (closed-form lowest rim point in 2, lean-side rim point in 3)",
             ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(main())
