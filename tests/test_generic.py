"""The generic multiple-model engine (contactjax.generic) against simulated ground truth.

- a plain task, free vs a user-defined point-on-plane contact (model class written to a
  file and loaded by path), on a numpy-simulated trial: frame accuracy and the pooled
  plane / tip length against the simulator's truth;
- the worked example (examples/side_contact.*): ``contactjax analyze --task`` end to end
  on a trial from the example's simulator, the new state found and the hole recovered;
- the example's side-on-rim gap against brute force (dense rim sampling, numpy), and the
  masked condition number against numpy's on the free columns.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from contactjax import cli, generic, hmm, hmm_model
from contactjax.generic import analyze_task, masked_condition_number
from contactjax.io import make_trial, save_trial
from contactjax.metrics import frame_accuracy
from contactjax.taskfile import load_task

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
sys.path.insert(0, str(EXAMPLES))
import side_contact  # noqa: E402

PLANE_MODEL = '''
import jax.numpy as jnp

class TipOnPlane:
    """A tool tip at distance tip_length along the tool z axis slides on a plane
    n . x = plane_offset, n = normalize((plane_tx, plane_ty, 1))."""
    params = ("plane_tx", "plane_ty", "plane_offset", "tip_length")
    init = {"plane_tx": 0.0, "plane_ty": 0.0, "plane_offset": 0.0, "tip_length": 0.05}
    bounds = {"tip_length": (0.0, 0.5), "plane_tx": (-1.0, 1.0), "plane_ty": (-1.0, 1.0)}

    def gap(self, params, p, rot):
        n = jnp.stack([params["plane_tx"], params["plane_ty"], 1.0])
        n = n / jnp.linalg.norm(n)
        return jnp.dot(n, p + params["tip_length"] * rot[:, 2]) - params["plane_offset"]
'''

PLANE_TASK = '''
[task]
name = "tip_on_plane"

[analysis]
window_s = 0.5
passes = 4

[hmm]
mean_duration = [1.5, 3.0]

[[states]]
name = "free"
model = "none"

[[states]]
name = "on_plane"
model = "tip_on_plane.py:TipOnPlane"
'''

TRUE_PLANE = dict(n=np.array([0.05, -0.03, 1.0]) / np.linalg.norm([0.05, -0.03, 1.0]), d=0.012, tip=0.08)


def _simulate_plane_trial(seed=0, rate=50.0):
    """Free (1) / tip on plane (2) alternating; independent numpy + scipy simulator."""
    rng = np.random.default_rng(seed)
    n, d, tip = TRUE_PLANE["n"], TRUE_PLANE["d"], TRUE_PLANE["tip"]
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    seq = [1, 2, 1, 2, 1, 2, 1]
    durs = [rng.uniform(1.2, 1.8) if s == 1 else rng.uniform(2.5, 3.5) for s in seq]
    edges = np.concatenate([[0.0], np.cumsum(durs)])
    t = np.arange(int(edges[-1] * rate)) / rate
    seg = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(seq) - 1)
    P = np.zeros((t.size, 3))
    rots: list = [None] * t.size
    for i, s in enumerate(seq):
        if s != 2:
            continue
        idx = np.flatnonzero(seg == i)
        u = (t[idx] - t[idx[0]]) / (t[idx[-1]] - t[idx[0]])
        tilt = np.radians(15 + 8 * np.sin(2 * np.pi * rng.uniform(2, 3) * u))
        az = rng.uniform(0, 2 * np.pi) + 2.0 * u
        a = (-np.cos(tilt)[:, None] * n + np.sin(tilt)[:, None] * (np.cos(az)[:, None] * e1 + np.sin(az)[:, None] * e2))
        x = d * n + (0.03 * np.cos(1.5 * u + i))[:, None] * e1 + (0.02 * np.sin(2.0 * u + i))[:, None] * e2
        P[idx] = x - tip * a
        for j, k in enumerate(idx):
            xa = np.cross(a[j], e2)
            xa /= np.linalg.norm(xa)
            rots[k] = np.stack([xa, np.cross(a[j], xa), a[j]], axis=1)
    for i, s in enumerate(seq):
        if s != 1:
            continue
        idx = np.flatnonzero(seg == i)
        lift = 0.04 * n
        ka = idx[0] - 1 if i > 0 else idx[-1] + 1
        kb = idx[-1] + 1 if i < len(seq) - 1 else idx[0] - 1
        pa, pb = P[ka] + (lift if i == 0 else 0), P[kb] + (lift if i == len(seq) - 1 else 0)
        u = (t[idx] - t[idx[0]]) / (t[idx[-1]] - t[idx[0]])
        sm = u**3 * (10 - 15 * u + 6 * u**2)
        P[idx] = pa + (pb - pa) * sm[:, None] + 0.03 * np.sin(np.pi * u)[:, None] * n
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix([rots[ka], rots[kb]]))
        for k, r in zip(idx, slerp(sm).as_matrix()):
            rots[k] = r
    R = Rotation.from_matrix(np.stack(rots)) * Rotation.from_rotvec(rng.normal(0, 2e-4, (t.size, 3)))
    q = R.as_quat()[:, [3, 0, 1, 2]]
    P = P + rng.normal(0, 2e-5, P.shape)
    return make_trial(t, P, q, np.asarray(seq)[seg], name="plane")


def test_plain_task_free_vs_user_plane_model(tmp_path):
    (tmp_path / "tip_on_plane.py").write_text(PLANE_MODEL)
    (tmp_path / "plane.toml").write_text(PLANE_TASK)
    spec = load_task(tmp_path / "plane.toml")
    tr = _simulate_plane_trial()
    res = analyze_task(tr, spec)
    assert set(np.unique(res.states)) <= {1, 2}
    acc = frame_accuracy(tr.state, res.states)
    assert acc >= 0.95, acc
    pr = res.properties
    n = np.array([pr["plane_tx"], pr["plane_ty"], 1.0])
    n /= np.linalg.norm(n)
    assert np.degrees(np.arccos(min(1.0, n @ TRUE_PLANE["n"]))) < 0.2
    assert abs(pr["plane_offset"] - TRUE_PLANE["d"]) < 1e-4
    assert abs(pr["tip_length"] - TRUE_PLANE["tip"]) < 2e-4
    assert 0 < res.uncertainties["tip_length"] < 1e-3
    assert res.diagnostics["converged"]


#: thresholds of the worked example (measured: accuracy 1.0, hole radius -23 um)
SIDE_ACCURACY = 0.9
SIDE_RADIUS_TOL = 1e-4  # m
SIDE_CENTRE_TOL = 3e-4  # m


def test_side_contact_example_end_to_end(tmp_path, capsys):
    tr = side_contact.simulate_side_trial(0)
    path = tmp_path / "side_trial.npz"
    save_trial(path, tr)
    out = tmp_path / "results"
    rc = cli.main(["analyze", str(path), "--task", str(EXAMPLES / "side_contact.toml"), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    d = json.loads((out / "side_trial.json").read_text())
    states = np.asarray(d["states"])
    assert states.shape == (tr.n_samples,) and set(np.unique(states)) <= {1, 2, 3}
    acc = frame_accuracy(tr.state, states)
    assert acc >= SIDE_ACCURACY, acc
    # the new state itself is found: most of its samples get it
    assert np.mean(states[tr.state == 3] == 3) >= SIDE_ACCURACY
    pr, truth = d["properties"], tr.truth
    assert abs(pr["hole_radius"] - truth["hole_radius"]) < SIDE_RADIUS_TOL
    assert abs(pr["peg_radius"] - truth["peg_radius"]) < SIDE_RADIUS_TOL
    assert np.linalg.norm(np.asarray(pr["hole_center"]) - truth["hole_center"]) < SIDE_CENTRE_TOL
    axis = np.asarray(truth["hole_axis"]) / np.linalg.norm(truth["hole_axis"])
    assert np.degrees(np.arccos(min(1.0, np.dot(pr["hole_axis"], axis)))) < 0.5
    assert d["config"]["engine"] == "generic" and d["config"]["states"] == ["free", "face", "side_on_rim"]


def _brute_side_gap(prm, p, rot, n_rim=20000, n_ax=4001):
    """min over dense rim points of the distance to the peg's axis segment, minus R (numpy)."""
    m = side_contact.SideOnRim()
    n = np.asarray(m.normal(prm))
    c = np.asarray(m.hole_centre(prm))
    u = np.cross(n, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    phi = np.linspace(0, 2 * np.pi, n_rim, endpoint=False)
    rim = c + float(prm["hole_radius"]) * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    a = rot[:, 2]
    s = np.clip((rim - p) @ a, 0.0, float(prm["peg_length"]))
    dist = np.linalg.norm(rim - p - s[:, None] * a, axis=1)
    return dist.min() - float(prm["peg_radius"])


def test_side_gap_matches_brute_force_and_the_simulator():
    tr = side_contact.simulate_side_trial(1, noise_pos=0.0, noise_rot=0.0)
    m = side_contact.SideOnRim()
    prm = {k: jnp.asarray(tr.truth[k]) for k in m.params}
    from contactjax.geometry import quat_to_rotmat

    rot = np.asarray(quat_to_rotmat(jnp.asarray(tr.quaternion)))
    gaps = np.asarray(jax.jit(jax.vmap(lambda p, r: m.gap(prm, p, r)))(jnp.asarray(tr.position), jnp.asarray(rot)))
    # the simulator puts the peg's side exactly on the rim in state 3, and off it elsewhere
    np.testing.assert_allclose(gaps[tr.state == 3], 0.0, atol=1e-9)
    rng = np.random.default_rng(0)
    for k in rng.choice(tr.n_samples, 25, replace=False):
        # dense sampling: error ~ Rh (2 pi / n_rim)^2 / 8, far below 1e-8 m
        assert gaps[k] == pytest.approx(_brute_side_gap(prm, tr.position[k], rot[k]), abs=2e-8)
    # the gap's gradient (envelope theorem) matches central finite differences
    k = int(np.flatnonzero(tr.state == 3)[10])
    f = jax.jit(lambda x: m.gap(dict(zip(m.params, x)), jnp.asarray(tr.position[k]), jnp.asarray(rot[k])))
    x0 = jnp.asarray([float(prm[n]) for n in m.params])
    g = np.asarray(jax.jit(jax.grad(f))(x0))
    for i in range(len(m.params)):
        h = 1e-7
        e = np.zeros(len(m.params))
        e[i] = h
        fd = (float(f(x0 + e)) - float(f(x0 - e))) / (2 * h)
        assert g[i] == pytest.approx(fd, abs=1e-6), m.params[i]


def test_masked_condition_number_matches_numpy_on_free_columns():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(40, 6)) * np.array([1.0, 1e3, 1e-3, 5.0, 1.0, 2.0])
    J[:, 4] = J[:, 0] + 1e-3 * rng.normal(size=40)  # nearly collinear with column 0
    for free in ([1, 1, 1, 1, 1, 1], [1, 0, 1, 1, 0, 1], [0, 1, 0, 0, 1, 0], [1, 0, 0, 0, 1, 0]):
        fm = np.asarray(free, bool)
        Jf = J[:, fm] / np.linalg.norm(J[:, fm], axis=0)
        ref = np.linalg.cond(Jf)
        got = float(masked_condition_number(jnp.asarray(J), jnp.asarray(fm)))
        assert got == pytest.approx(ref, rel=1e-6)
    Jz = J.copy()
    Jz[:, 2] = 0.0
    assert np.isinf(float(masked_condition_number(jnp.asarray(Jz), jnp.ones(6, bool))))
    assert np.isfinite(float(masked_condition_number(jnp.asarray(Jz), jnp.asarray([1, 1, 0, 1, 1, 1], bool))))


def test_too_short_trials_and_windows_are_refused_at_the_boundary(tmp_path):
    from contactjax.segment import AnalysisError

    spec = load_task(EXAMPLES / "side_contact.toml")
    tr = side_contact.simulate_side_trial(0)
    short = make_trial(tr.t[:30], tr.position[:30], tr.quaternion[:30], name="short", source="short.npz")
    with pytest.raises(AnalysisError, match="short.npz: trial lasts .* shorter than one 0.5 s window"):
        analyze_task(short, spec)
    # at 8 Hz a 0.5 s window holds 5 samples: too few for the 8 side-model parameters
    slow = make_trial(tr.t[::12], tr.position[::12], tr.quaternion[::12], name="slow", source="slow.npz")
    with pytest.raises(AnalysisError, match=r"side_contact.toml: key 'analysis.window_s': .* holds 5 samples of slow.npz"):
        analyze_task(slow, spec)


@pytest.mark.parametrize("active, use_other, m", [([0, 1, 2], True, 4), ([0, 2], False, 3), ([1, 2], True, 1)])
def test_decode_equals_dense_expanded_chain(active, use_other, m):
    """generic._decode (structured min-duration decoder on the sub-HMM) gives the path of
    the dense expanded chain, with masked samples and exact ties."""
    rng = np.random.default_rng(m)
    K = 4
    A = rng.random((K, K)) + np.eye(K) * 5
    A[0, 3] = 0.0  # a structural zero
    A /= A.sum(1, keepdims=True)
    pi = rng.dirichlet(np.ones(K))
    li, lt = generic._sub_hmm(A, pi, active, use_other, 0.02, np.array([1.0, 2.0]))
    Kh = li.shape[0]
    T, D = 64, 2
    means = np.round(rng.normal(0, 2, (Kh, D)), 1)
    # runs of exactly m samples of one state each: the minimum duration binds
    seq = np.repeat(rng.integers(Kh, size=T // m + 1), m)[:T]
    obs = np.round(means[seq] + rng.normal(0, 0.5, (T, D)), 1)
    om = rng.random((T, D)) > 0.15
    om[10:13] = False  # samples with no observation at all
    sds = np.full((Kh, D), 0.7)
    lpe, lAe, so = hmm_model.expand_log_min_duration(li, lt, m)  # the dense chain, same log values
    le = hmm.gaussian_log_emissions(jnp.asarray(obs), jnp.asarray(om), jnp.asarray(means), jnp.log(jnp.asarray(sds)))
    for length in (T, 50):
        want, _ = hmm.viterbi(lpe, lAe, le[:, so], jnp.asarray(om.any(axis=1)), length)
        got = generic._decode(obs, om, means, sds, li, lt, m, length)
        assert np.array_equal(got, np.asarray(so)[np.asarray(want)])
