"""Forward kinematics (contactjax.kinematics) against an independent NumPy reference.

The reference multiplies the textbook closed-form 4x4 DH link matrices (Spong's
standard form, Craig's modified form) written out entry by entry; the library
composes elementary rotations and translations in JAX. Jacobians from
``jax.jacfwd`` are checked against central finite differences of the reference
(step 1e-6, error O(h^2) ~ 1e-12, tolerance 1e-7). Joint-angle trials through FK
must equal their poses within 1e-9 m, and analysing a joints trial must give
the same states as analysing its poses trial.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from contactjax.io import TrialError, load_trial, make_trial
from contactjax.kinematics import (
    Chain,
    RobotError,
    fk,
    fk_matrix,
    load_robot,
    make_chain,
    phantom,
    poses_from_joints,
)
from contactjax.readers import load_any
from contactjax.simulate import simulate_many

# --------------------------------------------------------------------------- reference


def dh_standard_np(a, alpha, d, theta):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_modified_np(a, alpha, d, theta):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def fk_np(table, q, convention, base=None, tool=None):
    """Reference FK for one joint vector; ``table`` rows (a, alpha, d, offset, prismatic)."""
    link = dh_standard_np if convention == "standard" else dh_modified_np
    m = np.eye(4) if base is None else np.array(base, dtype=float)
    tool = np.eye(4) if tool is None else tool
    for (a, alpha, d, off, pris), qi in zip(table, q):
        theta, dd = (off, d + qi) if pris else (off + qi, d)
        m = m @ link(a, alpha, dd, theta)
    return m @ tool


def random_transform(rng):
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    m[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return m


def random_table(rng, n, prismatic=(2,)):
    return [
        (rng.uniform(-0.2, 0.2), rng.uniform(-np.pi, np.pi), rng.uniform(-0.2, 0.2),
         rng.uniform(-np.pi, np.pi), i in prismatic)
        for i in range(n)
    ]


def chain_of(table, convention, base, tool):
    cols = list(zip(*table))
    return make_chain(cols[0], cols[1], cols[2], cols[3], prismatic=cols[4],
                      convention=convention, base=base, tool=tool, name="random")


def quat_to_rot_np(q):
    """Own scalar-first quaternion -> rotation matrix (scipy takes scalar-last)."""
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]]).as_matrix()


# --------------------------------------------------------------------------- FK values


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_fk_matches_numpy_product(convention):
    rng = np.random.default_rng(11 if convention == "standard" else 12)
    table = random_table(rng, 6)
    base, tool = random_transform(rng), random_transform(rng)
    chain = chain_of(table, convention, base, tool)
    q = rng.uniform(-np.pi, np.pi, size=(12, 6))  # (12, 6): the shape the FD test reuses
    pos, quat = fk(chain, q)
    ref = np.stack([fk_np(table, qk, convention, base, tool) for qk in q])
    np.testing.assert_allclose(np.asarray(pos), ref[:, :3, 3], rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(quat_to_rot_np(quat), ref[:, :3, :3], rtol=0, atol=1e-13)


def test_conventions_differ():
    # the same numbers in the two conventions are different robots (guards a swapped branch)
    rng = np.random.default_rng(3)
    table = random_table(rng, 4, prismatic=())
    q = rng.uniform(-1, 1, size=(4,))
    std = fk_matrix(chain_of(table, "standard", np.eye(4), np.eye(4)), q)
    mod = fk_matrix(chain_of(table, "modified", np.eye(4), np.eye(4)), q)
    assert np.abs(np.asarray(std) - np.asarray(mod)).max() > 1e-2


def test_phantom_model():
    chain = phantom()
    assert chain.n_joints == 6 and chain.name == "phantom"
    m0 = np.asarray(fk_matrix(chain, jnp.zeros(6)))
    # home pose: upper arm 0.14 m forward, forearm 0.135 m down, tool z down
    np.testing.assert_allclose(m0[:3, 3], [0.14, 0.0, -0.135], atol=1e-15)
    np.testing.assert_allclose(m0[:3, 2], [0.0, 0.0, -1.0], atol=1e-15)
    # the gimbal axes meet at the forearm tip: joints 4-6 never move the tool origin
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.concatenate([rng.uniform(-1, 1, 3), np.zeros(3)])
        q2 = q.copy()
        q2[3:] = rng.uniform(-np.pi, np.pi, 3)
        p1 = np.asarray(fk_matrix(chain, q))[:3, 3]
        p2 = np.asarray(fk_matrix(chain, q2))[:3, 3]
        np.testing.assert_allclose(p1, p2, atol=1e-15)
    # and the three arm joints against the reference product
    table = [(0.0, np.pi / 2, 0.0, 0.0, False), (0.14, 0.0, 0.0, 0.0, False),
             (0.0, np.pi / 2, 0.0, 0.0, False), (0.0, -np.pi / 2, 0.135, 0.0, False),
             (0.0, np.pi / 2, 0.0, 0.0, False), (0.0, 0.0, 0.0, 0.0, False)]
    q = rng.uniform(-np.pi, np.pi, size=(16, 6))
    ref = np.stack([fk_np(table, qk, "standard") for qk in q])
    pos, quat = fk(chain, q)
    np.testing.assert_allclose(np.asarray(pos), ref[:, :3, 3], atol=1e-15)
    np.testing.assert_allclose(quat_to_rot_np(quat), ref[:, :3, :3], atol=1e-13)


# --------------------------------------------------------------------------- transforms


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_jacobian_vs_finite_differences(convention):
    rng = np.random.default_rng(21)
    table = random_table(rng, 6)
    base, tool = random_transform(rng), random_transform(rng)
    chain = chain_of(table, convention, base, tool)
    h = 1e-6
    jac_m = jax.jit(jax.jacfwd(fk_matrix, argnums=1))
    jac_q = jax.jit(jax.jacfwd(lambda c, x: fk(c, x[None])[1][0], argnums=1))
    for _ in range(2):
        q = rng.uniform(-np.pi, np.pi, size=6)
        jac = np.asarray(jac_m(chain, jnp.asarray(q)))  # (4, 4, 6)
        fd = np.empty((4, 4, 6))
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            fd[..., j] = (fk_np(table, q + e, convention, base, tool)
                          - fk_np(table, q - e, convention, base, tool)) / (2 * h)
        np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-7)
        if convention != "standard":
            continue
        # the quaternion output is differentiable too (same branch at +-h)
        jq = np.asarray(jac_q(chain, jnp.asarray(q)))
        # all 12 shifted joint vectors in one batched call
        shifted = np.concatenate([q + h * np.eye(6), q - h * np.eye(6)])
        qs = np.asarray(fk(chain, shifted)[1])
        fdq = ((qs[:6] - qs[6:]) / (2 * h)).T
        np.testing.assert_allclose(jq, fdq, rtol=0, atol=1e-7)


def test_gradient_wrt_link_lengths():
    # differentiable in the chain's parameters (e.g. for kinematic calibration)
    rng = np.random.default_rng(5)
    table = random_table(rng, 4, prismatic=())
    chain = chain_of(table, "standard", np.eye(4), np.eye(4))
    q = rng.uniform(-1, 1, size=4)
    g = jax.jit(jax.grad(lambda c: fk_matrix(c, q)[0, 3]))(chain).a
    h = 1e-6
    fd = []
    for i in range(4):
        tp = [list(r) for r in table]
        tm = [list(r) for r in table]
        tp[i][0] += h
        tm[i][0] -= h
        fd.append((fk_np(tp, q, "standard")[0, 3] - fk_np(tm, q, "standard")[0, 3]) / (2 * h))
    np.testing.assert_allclose(np.asarray(g), fd, atol=1e-8)


def test_vmap_jit_batch_shapes():
    chain = phantom()
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, size=(3, 20, 6))  # 3 trials x 20 samples
    pos_b, quat_b = fk(chain, q)
    assert pos_b.shape == (3, 20, 3) and quat_b.shape == (3, 20, 4)
    pos_v, quat_v = jax.jit(jax.vmap(lambda x: fk(chain, x)))(jnp.asarray(q))
    np.testing.assert_allclose(pos_b, pos_v, atol=1e-15)
    np.testing.assert_allclose(quat_b, quat_v, atol=1e-15)
    # integer joint angles are promoted, not truncated
    np.testing.assert_allclose(fk(chain, np.zeros((2, 6), dtype=int))[0], fk(chain, np.zeros((2, 6)))[0])
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 6\)"):
        fk(chain, q[..., :5])


def test_poses_from_joints_continuous_quaternions():
    chain = phantom()
    s = np.linspace(0, 1, 400)[:, None]
    q = np.sin(2 * np.pi * s * np.arange(1, 7)) * 2.5  # sweeps through branch changes
    pos, quat = poses_from_joints(chain, q)
    assert quat[0, 0] >= 0
    assert np.all(np.einsum("ij,ij->i", quat[1:], quat[:-1]) > 0)
    p_raw, q_raw = fk(chain, q)
    np.testing.assert_allclose(pos, p_raw, atol=0)
    np.testing.assert_allclose(quat_to_rot_np(quat), quat_to_rot_np(np.asarray(q_raw)), atol=1e-14)


# --------------------------------------------------------------------------- TOML files


TOML_ARM = """
name = "test-arm"
convention = "{convention}"
angle_unit = "deg"

[[joint]]
a = 0.05
alpha = 90.0
d = 0.10
offset = 10.0

[[joint]]
a = 0.14
alpha = 0.0
d = 0.0

[[joint]]
a = 0.0
alpha = -90.0
d = 0.02
offset = 5.0
type = "prismatic"

[[joint]]
a = 0.0
alpha = 90.0
d = 0.135

[base]
translation = [0.4, -0.1, 0.2]
rpy = [10.0, -20.0, 30.0]

[tool]
translation = [0.0, 0.01, 0.05]
quaternion = [0.9238795325112867, 0.3826834323650898, 0.0, 0.0]
"""


def _toml_reference(convention):
    deg = np.pi / 180
    table = [(0.05, 90 * deg, 0.10, 10 * deg, False), (0.14, 0.0, 0.0, 0.0, False),
             (0.0, -90 * deg, 0.02, 5 * deg, True), (0.0, 90 * deg, 0.135, 0.0, False)]
    base = np.eye(4)
    base[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    base[:3, 3] = [0.4, -0.1, 0.2]
    tool = np.eye(4)
    tool[:3, :3] = Rotation.from_rotvec([np.pi / 4, 0, 0]).as_matrix()
    tool[:3, 3] = [0.0, 0.01, 0.05]
    return table, base, tool


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_toml_robot_matches_reference(tmp_path, convention):
    path = tmp_path / "arm.toml"
    path.write_text(TOML_ARM.format(convention=convention))
    chain = load_robot(path)
    assert chain.name == "test-arm" and chain.prismatic == (False, False, True, False)
    table, base, tool = _toml_reference(convention)
    q = np.random.default_rng(4).uniform(-1, 1, size=(10, 4))
    ref = np.stack([fk_np(table, qk, convention, base, tool) for qk in q])
    pos, quat = fk(chain, q)
    np.testing.assert_allclose(np.asarray(pos), ref[:, :3, 3], atol=1e-14)
    np.testing.assert_allclose(quat_to_rot_np(quat), ref[:, :3, :3], atol=1e-13)


@pytest.mark.parametrize(
    "edit,expect",
    [
        (lambda s: s.replace('convention = "standard"', 'convention = "craig"'), "key 'convention'"),
        (lambda s: s.replace("d = 0.135", "dd = 0.135"), "key 'joint[3].dd': unknown key"),
        (lambda s: s.replace("a = 0.14\n", ""), "key 'joint[1].a': missing"),
        (lambda s: s.replace("rpy = [10.0, -20.0, 30.0]", "rpy = [10.0, -20.0]"), "key 'base.rpy'"),
        (lambda s: s.replace("0.9238795325112867", "0.5"), "key 'tool.quaternion'"),
        (lambda s: s.replace('type = "prismatic"', 'type = "ball"'), "key 'joint[2].type'"),
        (lambda s: s.replace("alpha = 0.0", 'alpha = "zero"'), "key 'joint[1].alpha'"),
        (lambda s: s + "\n[[joint\n", "invalid TOML"),
    ],
)
def test_toml_errors_name_file_and_key(tmp_path, edit, expect):
    path = tmp_path / "bad.toml"
    path.write_text(edit(TOML_ARM.format(convention="standard")))
    with pytest.raises(RobotError) as ei:
        load_robot(path)
    assert str(path) in str(ei.value) and expect in str(ei.value)


def test_robot_not_found_is_trial_error(tmp_path):
    with pytest.raises(TrialError, match="robot file not found"):
        load_robot(tmp_path / "nope.toml")


# --------------------------------------------------------------------------- joint trials


def _reference_poses(table, joints, base, tool):
    ms = np.stack([fk_np(table, qk, "standard", base, tool) for qk in joints])
    quat = Rotation.from_matrix(ms[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
    return ms[:, :3, 3], quat, ms[:, :3, :3]


def test_joint_trial_npz_and_csv_equal_reference(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text(TOML_ARM.format(convention="standard"))
    table, base, tool = _toml_reference("standard")
    t = np.arange(200) / 100.0
    joints = 0.6 * np.sin(np.outer(t, [1.0, 1.7, 0.3, 2.3]) + [0.1, 0.5, 0.0, 1.0])
    joints[:, 2] *= 0.05  # prismatic joint: a few cm
    pos_ref, _, rot_ref = _reference_poses(table, joints, base, tool)

    np.savez(tmp_path / "j.npz", t=t, joints=joints)
    header = "t," + ",".join(f"q{j + 1}" for j in range(4))
    rows = [",".join(repr(float(v)) for v in (tk, *qk)) for tk, qk in zip(t, joints)]
    (tmp_path / "j.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    for trial in (load_trial(tmp_path / "j.npz", robot=path), load_any(tmp_path / "j.csv", robot=str(path))):
        assert np.abs(trial.position - pos_ref).max() < 1e-9
        np.testing.assert_allclose(quat_to_rot_np(trial.quaternion), rot_ref, atol=1e-12)
    with pytest.raises(TrialError, match="has 4 joint column"):
        load_trial(tmp_path / "j.npz", robot="phantom")


def _ik(chain, p_target, r_target, q0, iters=30):
    """Damped Gauss-Newton IK per sample, warm-started along the trial (test helper only)."""

    def residual(q, p, r):
        m = fk_matrix(chain, q)
        return jnp.concatenate([m[:3, 3] - p, 0.1 * (m[:3, :3] - r).reshape(-1)])

    jac = jax.jacfwd(residual)

    def solve(q, target):
        p, r = target

        def step(q, _):
            res, jm = residual(q, p, r), jac(q, p, r)
            dq = jnp.linalg.solve(jm.T @ jm + 1e-12 * jnp.eye(q.shape[0]), -jm.T @ res)
            return q + dq, None

        q, _ = jax.lax.scan(step, q, None, length=iters)
        return q, q

    _, qs = jax.jit(lambda q0, p, r: jax.lax.scan(solve, q0, (p, r)))(q0, p_target, r_target)
    return np.asarray(qs)


@pytest.mark.xdist_group("cli_trials")  # test_cli's trial lengths: one worker compiles them once
def test_joint_trial_analysis_equals_pose_trial(tmp_path):
    """A simulated trial given as PHANToM joint angles analyses like its poses."""
    from contactjax import AnalysisConfig, analyze

    (sim,) = simulate_many(1, seed=3, rate=50)  # the trial of test_readers / test_cli
    rot_sim = quat_to_rot_np(sim.quaternion)
    # mount the robot so that the trial's mean pose is the arm's home pose with the
    # wrist bent 90 deg (tool rotated about x), away from the gimbal singularity
    deg = np.pi / 180
    tool = np.eye(4)
    tool[:3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    home = fk_np([(0.0, 90 * deg, 0.0, 0.0, False), (0.14, 0.0, 0.0, 0.0, False),
                  (0.0, 90 * deg, 0.0, 0.0, False), (0.0, -90 * deg, 0.135, 0.0, False),
                  (0.0, 90 * deg, 0.0, 0.0, False), (0.0, 0.0, 0.0, 0.0, False)],
                 np.zeros(6), "standard", np.eye(4), tool)
    r_mean = Rotation.from_matrix(rot_sim).mean().as_matrix()
    base = np.eye(4)
    base[:3, :3] = r_mean @ home[:3, :3].T
    base[:3, 3] = sim.position.mean(axis=0) - base[:3, :3] @ home[:3, 3]
    robot = tmp_path / "phantom_mounted.toml"
    text = (Path(__import__("contactjax").__file__).parent / "robots" / "phantom.toml").read_text()
    rb = Rotation.from_matrix(base[:3, :3]).as_quat()[[3, 0, 1, 2]]
    text = text.replace("translation = [0.0, 0.0, 0.0]\nrpy = [0.0, 0.0, 0.0]",
                        f"translation = {json.dumps(base[:3, 3].tolist())}\nquaternion = {json.dumps(rb.tolist())}")
    text = text.replace("quaternion = [1.0, 0.0, 0.0, 0.0]",
                        f"quaternion = {json.dumps(Rotation.from_matrix(tool[:3, :3]).as_quat()[[3, 0, 1, 2]].tolist())}")
    robot.write_text(text)
    chain = load_robot(robot)
    np.testing.assert_allclose(np.asarray(chain.base), base, atol=1e-15)
    np.testing.assert_allclose(np.asarray(chain.tool), tool, atol=1e-15)

    joints = _ik(chain, jnp.asarray(sim.position), jnp.asarray(rot_sim), jnp.zeros(6))
    table = [(0.0, 90 * deg, 0.0, 0.0, False), (0.14, 0.0, 0.0, 0.0, False),
             (0.0, 90 * deg, 0.0, 0.0, False), (0.0, -90 * deg, 0.135, 0.0, False),
             (0.0, 90 * deg, 0.0, 0.0, False), (0.0, 0.0, 0.0, 0.0, False)]
    pos_ref, quat_ref, rot_ref = _reference_poses(table, joints, base, tool)
    # the joint angles reproduce the simulated motion (IK converged)
    assert np.abs(pos_ref - sim.position).max() < 1e-9
    assert np.abs(rot_ref - rot_sim).max() < 1e-9

    np.savez(tmp_path / "arm.npz", t=sim.t, joints=joints, state=sim.state)
    joint_trial = load_trial(tmp_path / "arm.npz", robot=robot)
    pose_trial = make_trial(sim.t, pos_ref, quat_ref, sim.state, name="poses")
    assert np.abs(joint_trial.position - pose_trial.position).max() < 1e-9
    np.testing.assert_allclose(quat_to_rot_np(joint_trial.quaternion), rot_ref, atol=1e-12)

    cfg = AnalysisConfig()
    a, b = analyze(joint_trial, cfg), analyze(pose_trial, cfg)
    np.testing.assert_array_equal(a.states, b.states)
    assert len(set(np.asarray(a.states).tolist())) >= 3
    for k in ("peg_radius", "peg_length", "hole_radius"):
        assert a.properties[k] == pytest.approx(b.properties[k], rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(a.properties["hole_center"], b.properties["hole_center"], atol=1e-9)


def test_chain_is_pytree():
    chain = phantom()
    leaves = jax.tree_util.tree_leaves(chain)
    assert len(leaves) == 6 and isinstance(chain, Chain)
