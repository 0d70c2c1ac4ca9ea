"""Forward kinematics of serial robot arms from Denavit–Hartenberg tables, in JAX.

A :class:`Chain` holds a DH table (standard or modified convention), a base
transform (robot base in the world frame) and a tool transform (tool frame in the
last link frame). :func:`fk` maps joint angles ``q (T, J)`` to the tool pose
``(position (T, 3) m, quaternion (T, 4) scalar-first)``; it is jit-compatible,
``vmap``-able and differentiable (``jax.jacfwd``), so joint-angle trials can be
analysed like pose trials and Jacobians come for free.

Conventions, per joint ``i`` with table row ``(a, alpha, d, offset)`` and joint
variable ``q_i``:

* revolute joint: ``theta = q_i + offset``, ``d`` fixed; prismatic joint:
  ``theta = offset``, ``d + q_i``.
* ``convention = "standard"`` (Denavit–Hartenberg 1955, Spong):
  ``A_i = Rz(theta) Tz(d) Tx(a) Rx(alpha)``.
* ``convention = "modified"`` (Craig): row ``i`` holds ``a_{i-1}, alpha_{i-1}``
  of the previous link, ``A_i = Rx(alpha) Tx(a) Rz(theta) Tz(d)``.
* tool pose in the world: ``base @ A_1 @ ... @ A_J @ tool``.

Robot files are TOML (read with :mod:`tomllib`); lengths in metres, angles in
``angle_unit`` (``"rad"`` default, or ``"deg"``)::

    name = "my-arm"
    convention = "standard"        # or "modified"
    angle_unit = "deg"             # unit of alpha, offset and rpy below

    [[joint]]                      # one table per joint, base to tip
    a = 0.0                        # link length (m)
    alpha = 90.0                   # link twist
    d = 0.0                        # link offset (m)
    offset = 0.0                   # joint-angle offset (theta = q + offset)
    type = "revolute"              # or "prismatic" (then q is added to d, in m)
    name = "shoulder"              # optional (default q1, q2, ...): matched against
                                   # sensor_msgs/JointState names in ROS bags

    [base]                         # optional: robot base in the world frame
    translation = [0.0, 0.0, 0.0]  # m
    rpy = [0.0, 0.0, 0.0]          # roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll)
    # or quaternion = [w, x, y, z]

    [tool]                         # optional: tool frame in the last link frame
    translation = [0.0, 0.0, 0.05]
    quaternion = [1.0, 0.0, 0.0, 0.0]

The built-in ``"phantom"`` model (``contactjax/robots/phantom.toml``) is a
PHANToM-style 6-joint arm like the paper's robot: base yaw, shoulder and elbow
(upper arm 0.14 m, forearm 0.135 m) and a 3-axis gimbal wrist whose axes meet at
the forearm tip.
"""

from __future__ import annotations

import math
import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .io import TrialError

__all__ = [
    "RobotError",
    "Chain",
    "make_chain",
    "load_robot",
    "resolve_robot",
    "phantom",
    "fk",
    "fk_matrix",
    "rotmat_to_quat",
    "poses_from_joints",
    "BUILTIN_ROBOTS",
]

#: Names accepted by :func:`load_robot` besides file paths.
BUILTIN_ROBOTS = ("phantom",)

_CONVENTIONS = ("standard", "modified")
_JOINT_TYPES = ("revolute", "prismatic")


class RobotError(TrialError):
    """Bad robot description; the message names the file, the key and the problem.

    A :class:`contactjax.io.TrialError` (the robot is part of a joint-angle
    trial's input), so callers that handle bad trials handle bad robots too.
    """


class Chain(eqx.Module):
    """A serial chain: DH table, base and tool transforms.

    Attributes:
        a: ``(J,)`` link lengths (m).
        alpha: ``(J,)`` link twists (rad).
        d: ``(J,)`` link offsets (m).
        offset: ``(J,)`` joint-variable offsets (rad for revolute joints).
        base: ``(4, 4)`` homogeneous transform of the robot base in the world frame.
        tool: ``(4, 4)`` homogeneous transform of the tool frame in the last link frame.
        prismatic: per joint, ``True`` for a prismatic joint (static).
        convention: ``"standard"`` or ``"modified"`` DH (static).
        name: model name (static).
        joint_names: one name per joint (static; default ``q1..qJ``), matched
            against ``sensor_msgs/JointState`` names in bags.
    """

    a: Float[Array, " J"]
    alpha: Float[Array, " J"]
    d: Float[Array, " J"]
    offset: Float[Array, " J"]
    base: Float[Array, "4 4"]
    tool: Float[Array, "4 4"]
    prismatic: tuple[bool, ...] = eqx.field(static=True)
    convention: str = eqx.field(static=True, default="standard")
    name: str = eqx.field(static=True, default="robot")
    joint_names: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def n_joints(self) -> int:
        """Number of joints ``J``."""
        return len(self.prismatic)


def _rz(theta):
    c, s = jnp.cos(theta), jnp.sin(theta)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, -s, z, z]), jnp.stack([s, c, z, z]), jnp.stack([z, z, o, z]), jnp.stack([z, z, z, o])]
    )


def _rx(alpha):
    c, s = jnp.cos(alpha), jnp.sin(alpha)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([o, z, z, z]), jnp.stack([z, c, -s, z]), jnp.stack([z, s, c, z]), jnp.stack([z, z, z, o])]
    )


def _trans(x, y, z):
    o = jnp.ones_like(x)
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([o, zero, zero, x]),
            jnp.stack([zero, o, zero, y]),
            jnp.stack([zero, zero, o, z]),
            jnp.stack([zero, zero, zero, o]),
        ]
    )


def _float(q) -> Array:
    """``q`` as a floating array (integer joint angles would truncate the transforms)."""
    q = jnp.asarray(q)
    return q if jnp.issubdtype(q.dtype, jnp.floating) else q.astype(jnp.asarray(0.0).dtype)


@jax.jit
def fk_matrix(chain: Chain, q: Float[Array, " J"]) -> Float[Array, "4 4"]:
    """Tool pose in the world as a ``(4, 4)`` homogeneous matrix, for one joint vector.

    Args:
        chain: the robot.
        q: ``(J,)`` joint variables (rad for revolute, m for prismatic joints).

    Returns:
        ``base @ A_1(q_1) @ ... @ A_J(q_J) @ tool`` (translation in metres).
    """
    q = _float(q)
    zero = jnp.zeros((), dtype=q.dtype)
    m = chain.base.astype(q.dtype)
    for i, is_prismatic in enumerate(chain.prismatic):
        a, alpha = chain.a[i], chain.alpha[i]
        if is_prismatic:
            theta, d = chain.offset[i] + zero, chain.d[i] + q[i]
        else:
            theta, d = chain.offset[i] + q[i], chain.d[i] + zero
        if chain.convention == "standard":
            step = _rz(theta) @ _trans(zero, zero, d) @ _trans(a + zero, zero, zero) @ _rx(alpha + zero)
        else:
            step = _rx(alpha + zero) @ _trans(a + zero, zero, zero) @ _rz(theta) @ _trans(zero, zero, d)
        m = m @ step
    return m @ chain.tool


def rotmat_to_quat(r: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """Scalar-first unit quaternion of a rotation matrix (Shepperd's method).

    Picks the numerically largest of ``w, x, y, z`` to divide by; the square roots
    see clamped arguments so gradients stay finite on every branch. The sign is
    whatever the chosen branch gives (``q`` and ``-q`` are the same rotation).
    """
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    tiny = 1e-30

    def branch_w():
        s = 2.0 * jnp.sqrt(jnp.maximum(1.0 + tr, tiny))
        return jnp.stack([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])

    def branch_x():
        s = 2.0 * jnp.sqrt(jnp.maximum(1.0 + r[0, 0] - r[1, 1] - r[2, 2], tiny))
        return jnp.stack([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])

    def branch_y():
        s = 2.0 * jnp.sqrt(jnp.maximum(1.0 + r[1, 1] - r[0, 0] - r[2, 2], tiny))
        return jnp.stack([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])

    def branch_z():
        s = 2.0 * jnp.sqrt(jnp.maximum(1.0 + r[2, 2] - r[0, 0] - r[1, 1], tiny))
        return jnp.stack([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])

    cands = jnp.stack([branch_w(), branch_x(), branch_y(), branch_z()])
    k = jnp.argmax(jnp.stack([tr, r[0, 0], r[1, 1], r[2, 2]]))
    q = cands[k]
    return q / jnp.linalg.norm(q)


def _fk_one(chain: Chain, q: Float[Array, " J"]) -> tuple[Float[Array, "3"], Float[Array, "4"]]:
    m = fk_matrix(chain, q)
    return m[:3, 3], rotmat_to_quat(m[:3, :3])


@jax.jit
def fk(chain: Chain, q: Float[Array, "*batch J"]) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch 4"]]:
    """Tool poses from joint variables.

    Args:
        chain: the robot.
        q: ``(..., J)`` joint variables, typically ``(T, J)`` (rad / m).

    Returns:
        ``(position (..., 3) m, quaternion (..., 4))``: tool-frame origin in the
        world and scalar-first unit quaternion (tool -> world). Quaternion signs
        are per sample (see :func:`poses_from_joints` for a continuous sequence).

    Jit-compiled (one compile per chain structure and ``q`` shape); differentiable
    in ``q`` and in the chain's arrays; ``vmap`` compatible.
    """
    q = _float(q)
    if q.ndim == 0 or q.shape[-1] != chain.n_joints:
        raise ValueError(
            f"q must have shape (..., {chain.n_joints}) for robot {chain.name!r}, got {q.shape}"
        )
    batch = q.shape[:-1]
    flat = q.reshape((-1, chain.n_joints))
    pos, quat = jax.vmap(_fk_one, in_axes=(None, 0))(chain, flat)
    return pos.reshape(batch + (3,)), quat.reshape(batch + (4,))


def poses_from_joints(chain: Chain, joints: Any) -> tuple[np.ndarray, np.ndarray]:
    """NumPy float64 tool poses of a joint-angle trial, with continuous quaternion signs.

    Args:
        chain: the robot.
        joints: ``(T, J)`` joint variables.

    Returns:
        ``(position (T, 3), quaternion (T, 4))``; the first quaternion has
        ``w >= 0`` and each later one is flipped, where needed, to lie in the same
        hemisphere as its predecessor (the rotation is unchanged).
    """
    q = np.asarray(joints, dtype=np.float64)
    pos, quat = fk(chain, jnp.asarray(q))
    pos = np.array(pos, dtype=np.float64)
    quat = np.array(quat, dtype=np.float64)
    if quat.shape[0]:
        signs = np.ones(quat.shape[0])
        signs[0] = -1.0 if quat[0, 0] < 0 else 1.0
        dots = np.einsum("ij,ij->i", quat[1:], quat[:-1])
        flips = np.where(dots < 0, -1.0, 1.0)
        signs[1:] = signs[0] * np.cumprod(flips)
        quat = quat * signs[:, None]
    return pos, quat


# ------------------------------------------------------------------ construction


def _quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rpy_to_matrix_np(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def _homogeneous(translation: Any = (0.0, 0.0, 0.0), rotation: Any = None) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    if rotation is not None:
        m[:3, :3] = np.asarray(rotation, dtype=np.float64)
    return m


def make_chain(
    a: Any,
    alpha: Any,
    d: Any,
    offset: Any = None,
    *,
    prismatic: Any = None,
    convention: str = "standard",
    base: Any = None,
    tool: Any = None,
    name: str = "robot",
    joint_names: Any = None,
) -> Chain:
    """Build a :class:`Chain` from DH columns (metres, radians).

    Args:
        a, alpha, d, offset: ``(J,)`` DH parameters (``offset`` defaults to zeros).
        prismatic: ``(J,)`` booleans (default: all revolute).
        convention: ``"standard"`` or ``"modified"``.
        base, tool: ``(4, 4)`` homogeneous transforms (default identity).
        name: model name.
        joint_names: ``(J,)`` names (default ``q1..qJ``).
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    n = a.shape[0]

    def col(x, what):
        arr = np.zeros(n) if x is None else np.asarray(x, dtype=np.float64).reshape(-1)
        if arr.shape != (n,):
            raise RobotError(f"{name}: '{what}' has {arr.shape[0]} entries, 'a' has {n}")
        return arr

    if convention not in _CONVENTIONS:
        raise RobotError(f"{name}: convention must be one of {_CONVENTIONS}, got {convention!r}")
    pris = tuple(bool(x) for x in (np.zeros(n, bool) if prismatic is None else np.asarray(prismatic).reshape(-1)))
    if len(pris) != n:
        raise RobotError(f"{name}: 'prismatic' has {len(pris)} entries, 'a' has {n}")
    b = np.eye(4) if base is None else np.asarray(base, dtype=np.float64)
    t = np.eye(4) if tool is None else np.asarray(tool, dtype=np.float64)
    for what, m in (("base", b), ("tool", t)):
        if m.shape != (4, 4):
            raise RobotError(f"{name}: '{what}' must be a (4, 4) transform, got shape {m.shape}")
    return Chain(
        a=jnp.asarray(a),
        alpha=jnp.asarray(col(alpha, "alpha")),
        d=jnp.asarray(col(d, "d")),
        offset=jnp.asarray(col(offset, "offset")),
        base=jnp.asarray(b),
        tool=jnp.asarray(t),
        prismatic=pris,
        convention=convention,
        name=str(name),
        joint_names=_joint_names(joint_names, n, name),
    )


def _joint_names(names: Any, n: int, src: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"q{i + 1}" for i in range(n))
    out = tuple(str(x) for x in names)
    if len(out) != n:
        raise RobotError(f"{src}: 'joint_names' has {len(out)} entries, 'a' has {n}")
    if len(set(out)) != n:
        raise RobotError(f"{src}: joint names must be distinct, got {list(out)}")
    return out


def _number(v: Any, src: str, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise RobotError(f"{src}: key '{key}': expected a finite number, got {v!r}")
    return float(v)


def _vector(v: Any, n: int, src: str, key: str) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        raise RobotError(f"{src}: key '{key}': expected a list of {n} numbers, got {v!r}")
    return [_number(x, src, key) for x in v]


def _transform(tbl: Any, src: str, key: str, to_rad: float) -> np.ndarray:
    if not isinstance(tbl, dict):
        raise RobotError(f"{src}: key '{key}': expected a table with translation and rpy/quaternion")
    unknown = sorted(set(tbl) - {"translation", "rpy", "quaternion"})
    if unknown:
        raise RobotError(
            f"{src}: key '{key}.{unknown[0]}': unknown key (allowed: translation, rpy, quaternion)"
        )
    trans = _vector(tbl.get("translation", [0.0, 0.0, 0.0]), 3, src, f"{key}.translation")
    if "rpy" in tbl and "quaternion" in tbl:
        raise RobotError(f"{src}: key '{key}': give either 'rpy' or 'quaternion', not both")
    rot = np.eye(3)
    if "rpy" in tbl:
        r, p, y = (x * to_rad for x in _vector(tbl["rpy"], 3, src, f"{key}.rpy"))
        rot = _rpy_to_matrix_np(r, p, y)
    elif "quaternion" in tbl:
        qv = np.asarray(_vector(tbl["quaternion"], 4, src, f"{key}.quaternion"))
        if abs(np.linalg.norm(qv) - 1.0) > 1e-6:
            raise RobotError(
                f"{src}: key '{key}.quaternion': norm {np.linalg.norm(qv):.6g}, expected a unit "
                "quaternion [w, x, y, z]"
            )
        rot = _quat_to_matrix_np(qv)
    return _homogeneous(trans, rot)


def chain_from_dict(cfg: dict, src: str = "<robot>") -> Chain:
    """Build a :class:`Chain` from the parsed TOML table (see the module docstring)."""
    allowed = {"name", "convention", "angle_unit", "joint", "base", "tool", "description"}
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise RobotError(f"{src}: key '{unknown[0]}': unknown key (allowed: {', '.join(sorted(allowed))})")
    name = cfg.get("name", Path(src).stem)
    if not isinstance(name, str):
        raise RobotError(f"{src}: key 'name': expected a string, got {name!r}")
    convention = cfg.get("convention", "standard")
    if convention not in _CONVENTIONS:
        raise RobotError(
            f"{src}: key 'convention': expected 'standard' or 'modified', got {convention!r}"
        )
    unit = cfg.get("angle_unit", "rad")
    if unit not in ("rad", "deg"):
        raise RobotError(f"{src}: key 'angle_unit': expected 'rad' or 'deg', got {unit!r}")
    to_rad = math.pi / 180.0 if unit == "deg" else 1.0
    joints = cfg.get("joint")
    if not isinstance(joints, list) or not joints or not all(isinstance(j, dict) for j in joints):
        raise RobotError(
            f"{src}: key 'joint': expected one or more [[joint]] tables (a, alpha, d, offset, type)"
        )
    cols: dict[str, list[float]] = {"a": [], "alpha": [], "d": [], "offset": []}
    pris = []
    names: list[str] = []
    for i, j in enumerate(joints):
        key = f"joint[{i}]"
        unknown = sorted(set(j) - {"a", "alpha", "d", "offset", "type", "name"})
        if unknown:
            raise RobotError(
                f"{src}: key '{key}.{unknown[0]}': unknown key (allowed: a, alpha, d, offset, type, name)"
            )
        for k in ("a", "alpha", "d"):
            if k not in j:
                raise RobotError(f"{src}: key '{key}.{k}': missing")
        kind = j.get("type", "revolute")
        if kind not in _JOINT_TYPES:
            raise RobotError(f"{src}: key '{key}.type': expected 'revolute' or 'prismatic', got {kind!r}")
        cols["a"].append(_number(j["a"], src, f"{key}.a"))
        cols["alpha"].append(_number(j["alpha"], src, f"{key}.alpha") * to_rad)
        cols["d"].append(_number(j["d"], src, f"{key}.d"))
        off = _number(j.get("offset", 0.0), src, f"{key}.offset")
        # a prismatic joint's offset is the fixed angle theta; a revolute one's is added to q
        cols["offset"].append(off * to_rad)
        pris.append(kind == "prismatic")
        jname = j.get("name", f"q{i + 1}")
        if not isinstance(jname, str) or not jname:
            raise RobotError(f"{src}: key '{key}.name': expected a non-empty string, got {jname!r}")
        names.append(jname)
    base = _transform(cfg["base"], src, "base", to_rad) if "base" in cfg else None
    tool = _transform(cfg["tool"], src, "tool", to_rad) if "tool" in cfg else None
    return make_chain(
        cols["a"], cols["alpha"], cols["d"], cols["offset"],
        prismatic=pris, convention=convention, base=base, tool=tool, name=name,
        joint_names=names,
    )


def load_robot(robot: str | os.PathLike) -> Chain:
    """Read a robot TOML file, or a built-in model by name (``"phantom"``).

    Raises:
        RobotError: file missing or unreadable, invalid TOML (line named), or an
            invalid table; the message names the file, the key and the problem.
    """
    if isinstance(robot, str) and robot in BUILTIN_ROBOTS:
        ref = resources.files("contactjax") / "robots" / f"{robot}.toml"
        return chain_from_dict(tomllib.loads(ref.read_text(encoding="utf-8")), f"<built-in {robot}>")
    p = Path(robot)
    src = str(robot)
    if not p.exists():
        raise RobotError(
            f"{src}: robot file not found (give a TOML file or one of: {', '.join(BUILTIN_ROBOTS)})"
        )
    if p.is_dir():
        raise RobotError(f"{src}: is a directory, expected a robot TOML file")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotError(f"{src}: cannot be read ({exc})") from None
    try:
        cfg = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RobotError(f"{src}: invalid TOML ({exc})") from None
    return chain_from_dict(cfg, src)


def resolve_robot(robot: Chain | str | os.PathLike) -> Chain:
    """A :class:`Chain` from a chain, a built-in name or a TOML path."""
    if isinstance(robot, Chain):
        return robot
    if isinstance(robot, (str, os.PathLike)):
        return load_robot(robot)
    raise RobotError(f"robot must be a Chain, a TOML path or one of {BUILTIN_ROBOTS}, got {type(robot).__name__}")


def phantom() -> Chain:
    """The built-in PHANToM-style 6-joint arm (see ``contactjax/robots/phantom.toml``)."""
    return load_robot("phantom")
