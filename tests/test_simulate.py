"""Tests of the peg-in-hole simulator (contactjax.simulate), numpy only.

References here are built independently of the simulator's constructions: the
touching rim point is found by brute-force sampling, rotations are hand-built.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from contactjax.io import Trial
from contactjax.simulate import (
    LIKELY_SEQUENCE,
    NOISE_PRESETS,
    PegHoleGeometry,
    SimConfig,
    check_trial,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_sequence,
    simulate_clean,
    simulate_many,
    simulate_trial,
)

GEOM_KEYS = {"peg_radius", "peg_length", "hole_radius", "hole_center", "hole_axis"}
ALLOWED = {1: {2, 3, 4}, 2: {1, 3}, 3: {1, 2, 4}, 4: {1, 2, 3}}


def runs(labels):
    """Run-length encoding: list of (label, start, stop)."""
    labels = np.asarray(labels)
    cut = np.flatnonzero(np.diff(labels)) + 1
    starts = np.concatenate([[0], cut])
    stops = np.concatenate([cut, [len(labels)]])
    return [(int(labels[a]), int(a), int(b)) for a, b in zip(starts, stops)]


def rodrigues(axis, angle):
    k = np.asarray(axis, float)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def touching_angles(position, quaternion, state, geo, n_rim=3600):
    """Tool-frame angle of the touching rim point, by brute force (NaN for 1 and 4).

    State 2: the lowest rim point; state 3: the rim point below the face farthest
    from the hole axis (the one on the wall).
    """
    R, L = geo.peg_radius, geo.peg_length
    n, c = geo.hole_axis, geo.hole_center
    phi = 2 * np.pi * np.arange(n_rim) / n_rim
    P = np.stack([R * np.cos(phi), R * np.sin(phi), np.full(n_rim, L)], axis=1)
    rot = quaternion_to_matrix(quaternion)
    out = np.full(len(state), np.nan)
    for i in np.flatnonzero((state == 2) | (state == 3)):
        x = position[i] + P @ rot[i].T
        y = x - c
        h = y @ n
        if state[i] == 2:
            j = np.argmin(h)
        else:
            rad = np.linalg.norm(y - np.outer(h, n), axis=1)
            j = np.argmax(np.where(h < 1e-9, rad, -np.inf))
        out[i] = phi[j]
    return out


def circular_spread(angles):
    """Largest deviation (rad) of angles from their circular mean."""
    m = np.angle(np.mean(np.exp(1j * angles)))
    return float(np.max(np.abs(np.angle(np.exp(1j * (angles - m))))))


# ----------------------------------------------------------------- clean geometry


CONFIGS = [
    (seed, ["likely", "unexpected"][seed % 2], ["fixed", "moving"][(seed // 2) % 2], [25, 100, 1000][seed % 3])
    for seed in range(12)  # every (sequence, contact point, rate) combination once
]


def test_clean_trials_pass_brute_force_check():
    seen = set()
    transitions = set()
    for seed, seq, flavour, rate in CONFIGS:
        cfg = SimConfig(rate=rate, sequence=seq, contact_point=flavour)
        t, p, q, s, geo, info = simulate_clean(np.random.default_rng(seed), cfg)
        rep = check_trial(t, p, q, s, geo)
        assert rep.ok, (seed, info["sequence"], rep.messages)
        assert rep.max_penetration <= 1e-7
        assert rep.max_contact_gap <= 1e-7 + geo.peg_radius * (1 - math.cos(math.pi / 720))
        # contact -> contact jumps stay moderate (bottom: the drop into the hole)
        assert rep.max_jump < 12e-3 and rep.max_jump_bottom < 4e-3
        assert rep.max_jump_angle < math.radians(4.0)
        seen |= set(info["sequence"])
        transitions |= {(a, b) for a, b in zip(info["sequence"][:-1], info["sequence"][1:])}
    assert seen == {1, 2, 3, 4}
    assert (2, 4) not in transitions
    assert {(1, 2), (2, 3), (3, 4), (4, 1)} <= transitions
    assert len(transitions) >= 7  # unexpected sequences bring other transitions


def test_extreme_geometries_pass_check():
    tight = PegHoleGeometry(4e-3, 0.15, 4e-3 / 0.99, [0.4, 0.0, 0.1], [0.0, 0.0, 1.0])
    n = np.array([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))])
    loose = PegHoleGeometry(12e-3, 0.15, 12e-3 / 0.95, [0.3, 0.2, 0.0], n)
    for k, geo in enumerate([tight, loose, tight, loose]):
        cfg = SimConfig(rate=40, sequence=[1, 2, 3, 4, 3, 2, 1, 3, 4, 2, 1, 4, 1],
                        contact_point=["fixed", "moving"][k % 2], geometry=geo)
        t, p, q, s, g, info = simulate_clean(np.random.default_rng(100 + k), cfg)
        assert g is geo
        rep = check_trial(t, p, q, s, geo)
        assert rep.ok, rep.messages


def test_check_catches_peg_pushed_into_face():
    cfg = SimConfig(rate=50, sequence="likely")
    t, p, q, s, geo, info = simulate_clean(np.random.default_rng(7), cfg)
    assert check_trial(t, p, q, s, geo).ok
    bad = p.copy()
    face = s == 2
    bad[face] -= 1e-3 * geo.hole_axis  # 1 mm into the block
    rep = check_trial(t, bad, q, s, geo)
    assert not rep.ok
    assert rep.violations[2] == face.sum()
    assert rep.violations[1] == rep.violations[3] == rep.violations[4] == 0
    assert 0.99e-3 < rep.max_penetration <= 1e-3 + 1e-9
    assert any("penetrate" in m for m in rep.messages)


def test_check_catches_free_sample_labelled_face():
    cfg = SimConfig(rate=50, sequence="likely")
    t, p, q, s, geo, info = simulate_clean(np.random.default_rng(8), cfg)
    (lab, a, b), *_ = runs(s)
    assert lab == 1
    s2 = s.copy()
    s2[(a + b) // 2] = 2
    rep = check_trial(t, p, q, s2, geo)
    assert not rep.ok
    assert rep.violations[2] == 1 and rep.violations[1] == 0
    assert any(m.startswith("state 2") for m in rep.messages)


def test_check_catches_lateral_penetration_and_bad_labels():
    cfg = SimConfig(rate=50, sequence="likely")
    t, p, q, s, geo, info = simulate_clean(np.random.default_rng(9), cfg)
    e1 = np.cross(geo.hole_axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    bad = p.copy()
    ins = np.flatnonzero(s == 4)
    i = ins[len(ins) // 2]  # deep in the hole
    bad[i] += (geo.clearance + 2e-4) * e1
    rep = check_trial(t, bad, q, s, geo)
    assert not rep.ok and rep.violations[4] == 1
    # a tilted entry labelled free (it touches the wall) or face (rim below the face)
    for wrong in (1, 2):
        s2 = s.copy()
        s2[s == 3] = wrong
        rep = check_trial(t, p, q, s2, geo)
        assert not rep.ok and rep.violations[wrong] > 0
    # a direct 2 -> 4 transition in the labels is refused by itself
    s3 = s.copy()
    s3[s == 3] = 2
    rep = check_trial(t, p, q, s3, geo)
    assert not rep.ok and any("2 -> 4" in m for m in rep.messages)


def test_check_penetration_threshold_of_tilted_entry():
    """Hand-built tilted entries: the highest rim point on the wall at depth h, tilt
    just below / above the tilt at which the opposite side meets the hole edge
    (2R/cos(theta) + h tan(theta) = 2Rh, solved here with brentq)."""
    from scipy.optimize import brentq

    R, L = 6e-3, 0.1
    Rh = R / 0.97
    n = np.array([math.sin(0.2), 0.0, math.cos(0.2)])
    c = np.array([0.4, 0.1, 0.05])
    geo = PegHoleGeometry(R, L, Rh, c, n)
    e = np.cross(n, [0.0, 1.0, 0.0])
    e /= np.linalg.norm(e)
    for h in (0.0, 0.5e-3, 2e-3):
        th_star = brentq(lambda th, h=h: 2 * R / math.cos(th) + h * math.tan(th) - 2 * Rh, 0.0, 1.0)
        for f, expect in ((0.97, True), (1.03, False)):
            th = f * th_star
            a = -n * math.cos(th) + e * math.sin(th)
            u = n * math.sin(th) + e * math.cos(th)
            rot = np.stack([u, np.cross(a, u), a], axis=1)
            p = c + Rh * e - h * n - R * u - L * a
            rep = check_trial(np.zeros(1), p[None], matrix_to_quaternion(rot)[None], np.array([3]), geo)
            assert rep.ok == expect, (h, f, rep.messages)
            assert (rep.max_penetration > 1e-7) == (not expect)


# ------------------------------------------------------------------------ labels


def test_labels_follow_sequence_and_segments():
    for seed in range(12):
        kind = ["likely", "unexpected"][seed % 2]
        cfg = SimConfig(rate=[25, 100, 333][seed % 3], sequence=kind)
        t, p, q, s, geo, info = simulate_clean(np.random.default_rng(seed), cfg)
        r = runs(s)
        assert [lab for lab, _, _ in r] == info["sequence"]
        if kind == "likely":
            assert info["sequence"] == list(LIKELY_SEQUENCE)
        else:
            assert info["sequence"] != list(LIKELY_SEQUENCE)
            assert 5 <= len(info["sequence"]) <= 9
        assert info["sequence"][0] == info["sequence"][-1] == 1
        for a, b in zip(info["sequence"][:-1], info["sequence"][1:]):
            assert b in ALLOWED[a]
        assert not np.any((s[:-1] == 2) & (s[1:] == 4))
        # segments: contiguous, consistent with the labels and the durations
        segs = info["segments"]
        assert segs[0][1] == 0.0
        for (lab, a, b), (slab, ts, te) in zip(r, segs):
            assert lab == slab
            assert np.isclose(t[a], ts) and np.isclose(te, b / cfg.rate)
            lo, hi = (1.0, 3.0) if lab == 1 else (1.5, 4.0)
            assert lo - 1.0 / cfg.rate <= te - ts <= hi + 1.0 / cfg.rate
        assert np.allclose(t, np.arange(len(t)) / cfg.rate, rtol=0, atol=1e-12)


def test_random_sequences():
    rng = np.random.default_rng(0)
    seqs = [random_sequence(rng, "unexpected") for _ in range(400)]
    pairs = set()
    full = 0
    for seq in seqs:
        assert seq[0] == seq[-1] == 1 and 5 <= len(seq) <= 9
        assert seq != list(LIKELY_SEQUENCE)
        for a, b in zip(seq[:-1], seq[1:]):
            assert b in ALLOWED[a]
            pairs.add((a, b))
        full += {2, 3, 4} <= set(seq)
    assert full / len(seqs) > 0.75
    assert {(1, 3), (1, 4), (3, 2), (4, 3), (4, 2)} <= pairs
    assert any(seq.count(4) >= 2 for seq in seqs)  # repeated insertions
    assert random_sequence(rng, "likely") == [1, 2, 3, 4, 1]
    with pytest.raises(ValueError):
        random_sequence(rng, "odd")


def test_config_validation():
    with pytest.raises(ValueError, match="2 -> 4"):
        SimConfig(sequence=[1, 2, 4, 1])
    with pytest.raises(ValueError, match="self-transition"):
        SimConfig(sequence=[1, 1, 2, 1])
    with pytest.raises(ValueError):
        SimConfig(sequence=[1, 5, 1])
    with pytest.raises(ValueError):
        SimConfig(contact_point="sliding")
    with pytest.raises(ValueError):
        SimConfig(rate=0)
    with pytest.raises(ValueError):
        PegHoleGeometry(5e-3, 0.1, 4e-3, [0, 0, 0], [0, 0, 1])  # hole smaller than peg
    assert SimConfig(sequence=[1, 3, 1]).sequence == (1, 3, 1)
    sp, sa = NOISE_PRESETS["high"]
    cfg = SimConfig.preset("high", rate=200)
    assert (cfg.noise_position, cfg.noise_angle, cfg.rate) == (sp, sa, 200)


# ------------------------------------------------------------- contact flavours


def test_fixed_flavour_keeps_contact_angle_moving_flavour_drifts():
    for flavour in ("fixed", "moving"):
        for seed in range(3):
            cfg = SimConfig(rate=50, sequence=[1, 2, 3, 2, 3, 4, 1, 3, 1], contact_point=flavour)
            t, p, q, s, geo, info = simulate_clean(np.random.default_rng(seed), cfg)
            ang = touching_angles(p, q, s, geo)
            for lab, a, b in runs(s):
                if lab not in (2, 3):
                    continue
                spread = circular_spread(ang[a:b])
                if flavour == "fixed":
                    assert spread <= math.radians(0.15), (lab, math.degrees(spread))
                else:
                    assert spread >= math.radians(12.0), (lab, math.degrees(spread))


# --------------------------------------------------------------- quaternions


def test_quaternion_convention_hand_built():
    # 90 deg about world x maps tool z to world -y
    qx = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])
    assert np.allclose(quaternion_to_matrix(qx) @ [0, 0, 1], [0, -1, 0], atol=1e-15)
    # 120 deg about (1,1,1) cycles the axes: tool z -> world x
    k = np.ones(3) / math.sqrt(3)
    q = np.concatenate([[math.cos(math.pi / 3)], math.sin(math.pi / 3) * k])
    assert np.allclose(quaternion_to_matrix(q) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    rng = np.random.default_rng(1)
    for _ in range(50):
        axis, angle = rng.normal(size=3), rng.uniform(0, math.pi)
        R = rodrigues(axis, angle)
        qq = matrix_to_quaternion(R)
        assert qq[0] >= 0 and np.isclose(np.linalg.norm(qq), 1)
        assert np.isclose(qq[0], math.cos(angle / 2))
        assert np.allclose(qq[1:], math.sin(angle / 2) * axis / np.linalg.norm(axis))
        assert np.allclose(quaternion_to_matrix(qq), R, atol=1e-14)


def test_simulated_quaternions_unit_scalar_first():
    tr = simulate_trial(np.random.default_rng(3), SimConfig(rate=100, noise_angle=0.0, noise_position=0.0))
    assert isinstance(tr, Trial)
    q = tr.quaternion
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", q[1:], q[:-1]) > 0)  # sign-continuous
    n = np.asarray(tr.truth["hole_axis"])
    # hand-built matrix from scalar-first (w, x, y, z): third column = tool z axis
    w, x, y, z = q.T
    zcol = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)
    ins = tr.state == 4
    assert ins.any()
    assert np.all(zcol[ins] @ (-n) > math.cos(math.radians(3)))  # peg aligned with the hole
    # the face-contact rim point lies on the face: lowest of 720 rim points at height ~0
    geo = PegHoleGeometry.from_dict(tr.truth)
    rot = quaternion_to_matrix(q)
    phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    P = np.stack([geo.peg_radius * np.cos(phi), geo.peg_radius * np.sin(phi),
                  np.full(720, geo.peg_length)], axis=1)
    for i in np.flatnonzero(tr.state == 2)[::10]:
        h = (tr.position[i] + P @ rot[i].T - geo.hole_center) @ n
        assert abs(h.min()) < 1e-7


# --------------------------------------------------------------------- noise


def test_noise_statistics():
    sp, sa = NOISE_PRESETS["high"]
    cfg = SimConfig(rate=1000, noise_position=sp, noise_angle=sa, sequence="likely")
    tr = simulate_trial(np.random.default_rng(11), cfg)
    t, p, q, s, geo, info = simulate_clean(np.random.default_rng(11), cfg)
    assert len(t) > 5000
    d = tr.position - p
    assert np.all(np.abs(d.mean(axis=0)) < 5 * sp / math.sqrt(len(t)))
    assert np.allclose(d.std(axis=0), sp, rtol=0.1)
    # rotation noise: Rot_clean^T Rot_noisy = exp([omega]x), omega ~ N(0, sa^2 I)
    rel = np.einsum("nji,njk->nik", quaternion_to_matrix(q), quaternion_to_matrix(tr.quaternion))
    omega = 0.5 * np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                            rel[:, 1, 0] - rel[:, 0, 1]], axis=1)  # small-angle log
    assert np.allclose(omega.std(axis=0), sa, rtol=0.1)
    # the noise-free config reproduces the clean poses exactly
    tr0 = simulate_trial(np.random.default_rng(11), SimConfig(rate=1000, noise_position=0.0,
                                                                noise_angle=0.0, sequence="likely"))
    assert np.allclose(tr0.position, p, atol=1e-15)


# --------------------------------------------------------------- truth, seeds


def test_truth_keys_units_and_json():
    cfg = SimConfig(rate=200, sequence="unexpected", contact_point="moving")
    tr = simulate_trial(np.random.default_rng(4), cfg, name="x1")
    assert tr.name == "x1"
    truth = tr.truth
    assert set(truth) == GEOM_KEYS | {"noise_position", "noise_angle", "rate", "sequence",
                                      "contact_point", "segments"}
    json.loads(json.dumps(truth))  # JSON-able
    assert 4e-3 <= truth["peg_radius"] <= 12e-3
    assert 0.95 <= truth["peg_radius"] / truth["hole_radius"] <= 0.99
    assert 0.05 <= truth["peg_length"] <= 0.15
    c, n = np.array(truth["hole_center"]), np.array(truth["hole_axis"])
    assert np.all(c >= [0.2, -0.3, 0.0]) and np.all(c <= [0.6, 0.3, 0.3])
    assert np.isclose(np.linalg.norm(n), 1.0) and n[2] >= math.cos(math.radians(20)) - 1e-12
    assert truth["noise_position"] == cfg.noise_position and truth["noise_angle"] == cfg.noise_angle
    assert truth["rate"] == 200.0 and truth["contact_point"] == "moving"
    assert [seg[0] for seg in truth["segments"]] == truth["sequence"]
    assert np.isclose(truth["segments"][-1][2], len(tr.t) / 200.0)
    # positions are metres near the hole (not millimetres)
    assert np.all(np.linalg.norm(tr.position - c, axis=1) < 0.4)
    assert set(PegHoleGeometry.random(np.random.default_rng(0)).to_dict()) == GEOM_KEYS


def test_reproducible_with_seed():
    cfg = SimConfig(rate=100, sequence="unexpected")
    a = simulate_trial(np.random.default_rng(21), cfg)
    b = simulate_trial(np.random.default_rng(21), cfg)
    c = simulate_trial(np.random.default_rng(22), cfg)
    for f in ("t", "position", "quaternion", "state"):
        assert np.array_equal(getattr(a, f), getattr(b, f))
    assert a.truth == b.truth
    assert a.truth != c.truth


def test_simulate_many():
    trials = simulate_many(4, seed=5, noise="low")
    assert [tr.name for tr in trials] == ["sim_000", "sim_001", "sim_002", "sim_003"]
    assert [tr.truth["sequence"] == [1, 2, 3, 4, 1] for tr in trials] == [True, False, True, False]
    assert [tr.truth["contact_point"] for tr in trials] == ["fixed", "fixed", "moving", "moving"]
    rates = [tr.truth["rate"] for tr in trials]
    assert all(25 <= r <= 1000 for r in rates) and len(set(rates)) > 1
    assert all(tr.truth["noise_position"] == NOISE_PRESETS["low"][0] for tr in trials)
    again = simulate_many(4, seed=5, noise="low")
    assert all(np.array_equal(x.position, y.position) for x, y in zip(trials, again))
    fixed = simulate_many(2, seed=1, rate=60.0)
    assert all(tr.truth["rate"] == 60.0 for tr in fixed)


# ------------------------------------------------------------------- motion


def test_motion_smooth_and_realistic_speeds():
    for seed in range(4):
        rate = 1000.0
        cfg = SimConfig(rate=rate, sequence=["likely", "unexpected"][seed % 2])
        t, p, q, s, geo, info = simulate_clean(np.random.default_rng(30 + seed), cfg)
        seg = info["segment_index"]
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) * rate
        same = seg[1:] == seg[:-1]
        assert v[same].max() < 0.25  # m/s
        for lab in (2, 3, 4):
            m = same & (s[1:] == lab)
            if m.any():
                assert np.median(v[m]) < 0.05
        # free segments join their neighbours continuously
        free_edge = (~same) & ((s[1:] == 1) | (s[:-1] == 1))
        assert v[free_edge].max() < 0.25
        # C1 within segments: bounded acceleration (a velocity jump of 5 mm/s at
        # 1 kHz would show as 5 m/s^2)
        acc = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1) * rate**2
        assert acc[seg[2:] == seg[:-2]].max() < 2.0
        # free motion stays within ~3-30 mm above the face away from the hole
        R = quaternion_to_matrix(q)
        b = p + geo.peg_length * R[:, :, 2]
        hb = (b - geo.hole_center) @ geo.hole_axis
        assert hb[s == 1].max() < 0.05
