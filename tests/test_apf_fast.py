"""The one-follower scalar APF (``apf._follower_command_one``, what ``follower_command`` runs at
F = 1) against the array path (``apf._follower_command_arrays``, the reference the offline study
runs): random ticks for every threat law, near and far from threats, inside shells, with the
safety filter active, leaders and peers close enough for the separation override."""
from __future__ import annotations

import numpy as np
import pytest

from mission_planner import apf
from mission_planner.apf import ApfParams

from test_apf_speed import MAX_THREATS, _load, _outputs, _random_inputs

N_TICKS = 150
TOL = 1e-9


def _call(fn, x: dict, worlds: list, limits: list, params: ApfParams, turn_rate: float):
    n = int(x["n_peers"])
    return fn(x["p"][None, :], x["v"][None, :], x["lead_p"], x["lead_v"], float(x["lead_az"]),
              float(x["lead_pitch"]), x["offset"][None, :], worlds[int(x["scenario"])],
              limits[int(x["scenario"])], params, x["others_p"][:n], x["others_v"][:n],
              lead_turn_rate=turn_rate) if fn is apf.follower_command else \
        fn(x["p"][None, :], x["v"][None, :], x["lead_p"], x["lead_v"], float(x["lead_az"]),
           float(x["lead_pitch"]), x["offset"][None, :], worlds[int(x["scenario"])],
           limits[int(x["scenario"])], params, x["others_p"][:n] if n else None,
           x["others_v"][:n] if n else None, turn_rate)


@pytest.mark.parametrize("law", apf.THREAT_LAWS)
def test_scalar_path_gives_the_array_paths_numbers(law, monkeypatch):
    worlds, limits = _load()
    rng = np.random.default_rng({"paper": 1, "smooth": 2, "cbf": 3}[law])
    variants = [ApfParams(threat_law=law), ApfParams(threat_law=law, slot_feedforward=True),
                ApfParams(threat_law=law, leader_as_printed=True, rotation="paper", d_des_m=250.0)]
    fallbacks = [0]
    arrays = apf._follower_command_arrays        # the reference, called directly below

    def counting(inner):
        def call(*a, **kw):
            fallbacks[0] += 1
            return inner(*a, **kw)
        return call
    # what the scalar path hands to the array code: the mapping (overrides) or the whole tick (shells)
    monkeypatch.setattr(apf, "_reference_command", counting(apf._reference_command))
    monkeypatch.setattr(apf, "_follower_command_arrays", counting(arrays))
    bad, exact, flags = [], 0, 0
    for i in range(N_TICKS):
        x = _random_inputs(rng, worlds, limits)
        params = variants[i % len(variants)]
        turn = float(rng.choice([0.0, rng.uniform(-0.1, 0.1)]))
        n_thr = len(worlds[int(x["scenario"])].threats)
        fast = _outputs(_call(apf.follower_command, x, worlds, limits, params, turn), n_thr)
        ref = _outputs(_call(arrays, x, worlds, limits, params, turn), n_thr)
        flags += bool(ref["separation_override"] or ref["escape_override"])
        same = True
        for k, r in ref.items():
            g = fast[k]
            if r.dtype == bool:
                ok = bool(np.array_equal(g, r))
            else:
                scale = max(1.0, float(np.nanmax(np.abs(np.where(np.isfinite(r), r, 0.0)), initial=0.0)))
                ok = bool(np.allclose(g, r, rtol=TOL, atol=TOL * scale, equal_nan=True)) \
                    and bool(np.array_equal(np.isfinite(g), np.isfinite(r)))
            same &= bool(np.array_equal(g, r, equal_nan=True))
            if not ok:
                bad.append((i, k, g, r))
        exact += same
    assert not bad, f"{len(bad)} mismatches, first: {bad[:3]}"
    # the scalar branch itself must have carried ticks of its own (not all went to the arrays)
    assert N_TICKS - fallbacks[0] >= 20, fallbacks[0]
    assert flags >= 10                  # ... and overrides were among them
    assert exact == N_TICKS             # bit for bit (the same operations in the same order)
    print(f"{law}: {exact}/{N_TICKS} bit-identical, {fallbacks[0]} through the array mapping")


def test_dispatch_by_shape():
    """Several followers in one call take the array path; one takes the scalar one."""
    worlds, limits = _load()
    rng = np.random.default_rng(5)
    xs = [_random_inputs(rng, worlds, limits) for _ in range(3)]
    x0 = xs[0]
    p = np.array([x["p"] for x in xs])
    v = np.array([x["v"] for x in xs])
    offs = np.array([x["offset"] for x in xs])
    w, lim = worlds[int(x0["scenario"])], limits[int(x0["scenario"])]
    many = apf.follower_command(p, v, x0["lead_p"], x0["lead_v"], 0.3, 0.0, offs, w, lim)
    assert many.velocity.shape == (3, 3)
    one = apf.follower_command(p[:1], v[:1], x0["lead_p"], x0["lead_v"], 0.3, 0.0, offs[:1], w, lim,
                               others_p=p[1:], others_v=v[1:])
    ref = apf._follower_command_arrays(p[:1], v[:1], x0["lead_p"], x0["lead_v"], 0.3, 0.0, offs[:1],
                                       w, lim, ApfParams(), p[1:], v[1:], 0.0)
    np.testing.assert_allclose(one.velocity, ref.velocity, rtol=TOL, atol=TOL)
    assert MAX_THREATS >= len(w.threats)


def test_point_query_gives_the_batched_bits():
    """``World.point_distances_and_normals`` (one point, plain floats) against the batched
    ``threat_distances_and_normals``: random points around every kind of surface, raised radars
    (below their base plane), inside, on top of and beside cylinders, with a buffer."""
    from mission_planner.frames import GeoPoint
    from mission_planner.world import AAA, Radar, World
    rng = np.random.default_rng(11)
    threats = (Radar("r", (1000.0, 1000.0, 0.0), 600.0), AAA("a", (2500.0, 1200.0, 100.0), 400.0, 900.0),
               Radar("raised", (1800.0, 2600.0, 300.0), 500.0), AAA("b", (400.0, 2500.0, 0.0), 300.0, 2000.0))
    worlds = [World((4000.0, 4000.0, 3000.0), threats, GeoPoint(0.0, 0.0, 0.0), b) for b in (0.0, 150.0)]
    worlds += [w.inflated(0.0) for w in _load()[0]]
    for w in worlds:
        p = rng.uniform([-500.0, -500.0, -200.0], [4500.0, 4500.0, 3200.0], size=(300, 3))
        for t in w.threats:                    # on and near each surface, and at its centre
            c = np.asarray(t.center, float)
            p = np.vstack([p, c + rng.normal(scale=1.0, size=(3, 3)),
                           c + rng.normal(size=(20, 3)) * (t.radius + rng.uniform(-50.0, 50.0, (20, 1)))])
        d, nrm = w.threat_distances_and_normals(p, reach=700.0)
        for i, q in enumerate(p.tolist()):
            dp, np_ = w.point_distances_and_normals(*q, reach=700.0)
            assert dp == d[i].tolist(), (q, dp, d[i])
            assert np.array_equal(np.array(np_).reshape(-1, 3), nrm[i]), (q, np_, nrm[i])


def test_one_slot_velocity_and_azimuth_are_the_array_ones():
    """The per-tick scalar forms of ``slot_velocities`` (one slot) and of the NED yaw -> ENU
    azimuth conversion give the array forms' bits."""
    import math

    from mission_planner.frames import ned_yaw_to_enu_azimuth, ned_yaw_to_enu_azimuth_float
    rng = np.random.default_rng(12)
    for _ in range(500):
        ideal, lead_p = rng.normal(size=(1, 3)) * 1e3, rng.normal(size=3) * 1e3
        lead_v, rate = rng.normal(size=3) * 50.0, float(rng.normal() * 0.1)
        r = ideal - lead_p[None, :]
        ref = np.repeat(lead_v[None, :], 1, axis=0)
        ref[:, 0] -= rate * r[:, 1]
        ref[:, 1] += rate * r[:, 0]
        assert np.array_equal(apf.slot_velocities(lead_v, ideal, lead_p, rate), ref)
    yaws = np.concatenate([rng.uniform(-7.0, 7.0, 3000), [0.0, -0.0, math.pi, -math.pi, 1.5 * math.pi]])
    for y in yaws.tolist():
        a, b = float(ned_yaw_to_enu_azimuth(y)), ned_yaw_to_enu_azimuth_float(y)
        assert a == b and math.copysign(1.0, a) == math.copysign(1.0, b), y


def test_one_slot_preview_is_the_array_preview():
    """``previewed_slot_velocity_one`` / ``previewed_feedforward_one`` / ``slot_velocity_one``
    (the follower's per-tick slot preview in floats) give the array functions' bits: random
    leaders' past and ahead points, slots, spans, rates and course leads, both rotations."""
    import math
    rng = np.random.default_rng(21)
    for k in range(1500):
        x0, y0, ax, ay = (rng.normal(size=4) * 10.0 ** rng.uniform(1, 4)).tolist()
        az0, aza, az = rng.uniform(-7.0, 7.0, 3).tolist()
        span = float(rng.uniform(0.5, 40.0))
        off = (rng.normal(size=3) * 200.0).tolist()
        lv = (rng.normal(size=3) * 50.0).tolist()
        rot = ("geometric", "paper")[k % 2]
        ref = apf.previewed_slot_velocities(np.array([x0, y0, 0.0]), az0, np.array([ax, ay, 0.0]), aza, span,
                                            np.array([off]), np.array(lv), rot)
        got = apf.previewed_slot_velocity_one(x0, y0, az0, ax, ay, aza, span, off, lv[2], rot)
        assert list(got) == ref[0].tolist()
        ideal = apf.ideal_positions(np.array(lv) * 30.0, az, 0.1, np.array([off]), rot)
        rate = float(rng.choice([0.0, rng.normal() * 0.05]))
        base = apf.slot_velocities(np.array(lv), ideal, np.array(lv) * 30.0, rate)
        assert list(apf.slot_velocity_one(lv, ideal[0].tolist(), (np.array(lv) * 30.0).tolist(), rate)) \
            == base[0].tolist()
        for lead_s in (0.0, 1.0, float(rng.uniform(0.0, 3.0))):
            want = apf.previewed_feedforward(ref, base, az, rate, lead_s)[0].tolist()
            have = apf.previewed_feedforward_one(got, base[0].tolist(), az, rate, lead_s)
            assert list(have) == want and all(math.copysign(1, a) == math.copysign(1, b)
                                              for a, b in zip(have, want))
