"""The per-tick APF (``follower_command`` at F = 1) is a speed refactor, not a retune.

(a) ``test_follower_command_reproduces_the_reference``: 500 seeded random ticks over scenarios
    1-3 (near and far from threats, inside shells, close neighbours, both threat laws) against
    ``tests/data/apf_reference.npz``, written by the code as it was before the speed work
    (``python -m tests.test_apf_speed --regenerate`` rewrites it: only do that on purpose).
(b) ``python -m tests.test_apf_speed`` prints microseconds per tick for the current code and,
    side by side in the same run, for ``mission_planner/apf.py`` as of ``BEFORE_COMMIT`` (read
    from git; skipped outside a checkout). No timing assertion: machines vary.
"""
from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mission_planner import apf
from mission_planner.apf import ApfParams
from mission_planner.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "tests" / "data" / "apf_reference.npz"
SCENARIOS = [ROOT / "missions" / f"scenario{i}.toml" for i in (1, 2, 3)]
BEFORE_COMMIT = "eadafb4"          # apf.py before the speed work
N_TICKS = 500
MAX_PEERS = 2
MAX_THREATS = 16
LAWS = ("paper", "smooth")
RTOL = 1e-9
#: the reference was recorded with the slot gain of its day (the default since is 0.12)
REFERENCE_K_P = 0.08
_PARAMS = [ApfParams(threat_law=law, k_p=REFERENCE_K_P) for law in LAWS]   # built once: the follower does too
TIMED_LAWS = LAWS + ("cbf",)       # the timing also runs the default law (not in the reference)
_PARAMS.append(ApfParams(threat_law="cbf"))


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    u = rng.normal(size=3)
    return u / np.linalg.norm(u)


def _random_inputs(rng: np.random.Generator, worlds: list, limits: list) -> dict:
    """One tick's inputs: a follower near a threat surface (inside, on the shell, in barrier
    range or far), a leader near or far from its slot, 0-2 peers, sometimes very close."""
    s = int(rng.integers(len(worlds)))
    world = worlds[s]
    size = np.asarray(world.size, float)
    kind = rng.uniform()
    if kind < 0.7 and world.threats:
        t = world.threats[int(rng.integers(len(world.threats)))]
        c = np.asarray(t.center, float)
        reach = t.radius + rng.uniform(-300.0, 1000.0)
        u = _random_direction(rng)
        u[2] = abs(u[2])
        p = c + reach * u
        if t.kind == "aaa":
            p[2] = rng.uniform(50.0, t.top() + 600.0)
        p[2] = max(p[2], 30.0)
    else:
        p = rng.uniform([0.0, 0.0, 100.0], [size[0], size[1], 3000.0])
    lim = limits[s]

    def velocity() -> np.ndarray:
        psi = rng.uniform(-math.pi, math.pi)
        sp = rng.uniform(lim.min_speed_mps, lim.max_speed_mps)
        return np.array([sp * math.cos(psi), sp * math.sin(psi), rng.uniform(-6.0, 6.0)])

    offset = np.array([rng.uniform(-250, 250), rng.uniform(-250, 50), rng.uniform(-150, 150)])
    lead_az = rng.uniform(-math.pi, math.pi)
    lead_pitch = rng.uniform(-0.15, 0.15)
    slot = apf.ideal_positions(np.zeros(3), lead_az, lead_pitch, offset[None, :])[0]
    if rng.uniform() < 0.25:                     # leader right next to us: separation override
        lead_p = p + _random_direction(rng) * rng.uniform(20.0, 120.0)
    else:
        lead_p = p - slot + rng.normal(scale=rng.choice([5.0, 80.0, 600.0]), size=3)
    n_peers = int(rng.integers(MAX_PEERS + 1))
    others_p = np.zeros((MAX_PEERS, 3))
    others_v = np.zeros((MAX_PEERS, 3))
    for k in range(n_peers):
        scale = rng.choice([40.0, 120.0, 400.0])
        others_p[k] = p + _random_direction(rng) * rng.uniform(0.3, 1.0) * scale
        others_v[k] = velocity()
    return dict(scenario=s, law=int(rng.integers(len(LAWS))), p=p, v=velocity(), lead_p=lead_p,
                lead_v=velocity(), lead_az=lead_az, lead_pitch=lead_pitch, offset=offset,
                n_peers=n_peers, others_p=others_p, others_v=others_v)


def _load() -> tuple[list, list]:
    scen = [load_scenario(p) for p in SCENARIOS]
    return [sc.world.inflated(0.0) for sc in scen], [sc.aircraft for sc in scen]


def _run(mod, x: dict, worlds: list, limits: list, i: int | None = None):
    g = (lambda k: x[k][i]) if i is not None else (lambda k: x[k])
    s, n = int(g("scenario")), int(g("n_peers"))
    params = _PARAMS[int(g("law"))]
    return mod.follower_command(g("p")[None, :], g("v")[None, :], g("lead_p"), g("lead_v"),
                                float(g("lead_az")), float(g("lead_pitch")), g("offset")[None, :],
                                worlds[s], limits[s], params, g("others_p")[:n], g("others_v")[:n])


def _outputs(cmd, n_threats: int) -> dict:
    f = cmd.forces
    d = np.full(MAX_THREATS, np.nan)
    d[:n_threats] = f.threat_distances[0]
    nrm = np.full((MAX_THREATS, 3), np.nan)
    nrm[:n_threats] = f.threat_normals[0]
    return dict(velocity=cmd.velocity[0], desired=cmd.desired[0], ideal=f.ideal[0],
                slot_error=f.slot_error[0], formation=f.formation[0], leader=f.leader[0],
                neighbours=f.neighbours[0], threat=f.threat[0], threat_weight=f.threat_weight[0],
                shell_active=f.shell_active[0], nearest_threat_m=f.nearest_threat_m[0],
                threat_distances=d, threat_normals=nrm,
                separation_override=cmd.separation_override[0],
                escape_override=cmd.escape_override[0], min_barrier_slack=cmd.min_barrier_slack[0])


def regenerate(seed: int = 20261214) -> None:
    """Write the reference from the code as it is now (run it only on the pre-refactor code)."""
    worlds, limits = _load()
    rng = np.random.default_rng(seed)
    rows_in, rows_out = [], []
    for _ in range(N_TICKS):
        x = _random_inputs(rng, worlds, limits)
        rows_in.append(x)
        rows_out.append(_outputs(_run(apf, x, worlds, limits), len(worlds[x["scenario"]].threats)))
    data = {f"in_{k}": np.array([r[k] for r in rows_in]) for k in rows_in[0]}
    data.update({f"out_{k}": np.array([r[k] for r in rows_out]) for k in rows_out[0]})
    REFERENCE.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(REFERENCE, **data)


def _reference() -> tuple[dict, dict]:
    z = np.load(REFERENCE)
    return ({k[3:]: z[k] for k in z.files if k.startswith("in_")},
            {k[4:]: z[k] for k in z.files if k.startswith("out_")})


def test_reference_covers_the_interesting_cases():
    _, out = _reference()
    assert out["separation_override"].sum() >= 25
    assert out["escape_override"].sum() >= 10
    assert out["shell_active"].sum() >= 100 and (~out["shell_active"]).sum() >= 100
    assert ((out["threat_weight"] > 0) & (out["threat_weight"] < 1)).sum() >= 10   # smooth law
    assert (out["nearest_threat_m"] < 0).sum() >= 10                               # inside


def test_follower_command_reproduces_the_reference():
    worlds, limits = _load()
    inp, out = _reference()
    n = len(inp["p"])
    rows = [_outputs(_run(apf, inp, worlds, limits, i), len(worlds[int(inp["scenario"][i])].threats))
            for i in range(n)]
    bad = []
    for k, ref in out.items():
        # all ticks of one output at once: np.allclose per tick and output was most of the time
        got = np.array([r[k] for r in rows])
        if ref.dtype == bool:
            ok = (got == ref).reshape(n, -1).all(axis=1)
        else:
            fin_g, fin_r = np.isfinite(got), np.isfinite(ref)
            scale = np.maximum(1.0, np.abs(np.where(fin_r, ref, 0.0)).reshape(n, -1).max(axis=1))
            atol = (RTOL * scale).reshape((n,) + (1,) * (ref.ndim - 1))
            with np.errstate(invalid="ignore"):
                close = np.where(fin_g & fin_r, np.abs(got - ref) <= atol + RTOL * np.abs(ref),
                                 (got == ref) | (np.isnan(got) & np.isnan(ref)))
            ok = (close & (fin_g == fin_r)).reshape(n, -1).all(axis=1)
        bad += [(int(i), k, got[i], ref[i]) for i in np.flatnonzero(~ok)]
    assert not bad, f"{len(bad)} mismatches, first: {bad[:3]}"


# ---------------------------------------------------------------------------- timing
def _git_show(path: str) -> str:
    return subprocess.run(["git", "show", f"{BEFORE_COMMIT}:{path}"], cwd=ROOT, capture_output=True,
                          text=True, check=True).stdout


def _before_modules():
    """``apf.py`` and ``world.py`` as of BEFORE_COMMIT, as the package ``_apf_before`` (its
    ``frames`` is today's), and today's worlds rebuilt with that ``World``; None outside git."""
    try:
        srcs = {m: _git_show(f"mission_planner/{m}.py") for m in ("world", "apf")}
    except (OSError, subprocess.CalledProcessError):
        return None
    import types
    from mission_planner import frames
    pkg = types.ModuleType("_apf_before")
    pkg.__path__ = []
    sys.modules["_apf_before"] = pkg
    sys.modules["_apf_before.frames"] = frames
    mods = {}
    for m, src in srcs.items():
        mod = types.ModuleType(f"_apf_before.{m}")
        mod.__package__ = "_apf_before"
        sys.modules[mod.__name__] = mod
        exec(compile(src, f"{BEFORE_COMMIT}:mission_planner/{m}.py", "exec"), mod.__dict__)
        mods[m] = mod
    ow = mods["world"]

    def convert(w):
        threats = tuple(ow.Radar(t.name, t.center, t.radius) if t.kind == "radar"
                        else ow.AAA(t.name, t.center, t.radius, t.height) for t in w.threats)
        return ow.World(w.size, threats, w.home, w.buffer)
    return mods["apf"], convert


def _timing_cases(worlds: list, limits: list) -> list[tuple[str, dict]]:
    """Named single ticks on scenario 3 (index 2): free flight, in a shell, separation override."""
    w = worlds[2]
    r1 = w.threats[0]
    base = dict(scenario=2, law=0, v=np.array([60.0, 0.0, 0.0]), lead_v=np.array([60.0, 0.0, 0.0]),
                lead_az=0.0, lead_pitch=0.0, offset=np.array([150.0, -150.0, -150.0]), n_peers=2)
    free_p = np.array([9000.0, 2500.0, 900.0])
    assert w.clearance(free_p)[0] > 700.0
    shell_p = np.asarray(r1.center) + np.array([r1.radius + 200.0, 0.0, 400.0])
    cases = []
    for name, p, lead_off, peer_off in (
            ("scen3 free, 2 peers", free_p, np.array([-150.0, 150.0, 150.0]), 300.0),
            ("scen3 in shell, 2 peers", shell_p, np.array([-150.0, 150.0, 150.0]), 300.0),
            ("scen3 free, peer at 60 m", free_p, np.array([-150.0, 150.0, 150.0]), 60.0)):
        x = dict(base, p=p, lead_p=p + lead_off,
                 others_p=np.array([p + [0.0, peer_off, 0.0], p + [0.0, -2 * peer_off, 0.0]]),
                 others_v=np.array([[60.0, 0.0, 0.0], [-60.0, 0.0, 0.0]]))
        for law in range(len(TIMED_LAWS)):
            cases.append((f"{name}, {TIMED_LAWS[law]}", dict(x, law=law)))
    # the threat side of the priority rule: the first scenario-3 reference tick that needs it
    inp, out = _reference()
    hits = np.flatnonzero(out["escape_override"] & ~out["separation_override"] & (inp["scenario"] == 2))
    if len(hits):
        i = int(hits[0])
        x = {k: v[i] for k, v in inp.items()}
        cases.append((f"scen3 reference tick {i} (escape), {LAWS[int(x['law'])]}", x))
    return cases


def _time(mod, x: dict, worlds: list, limits: list, repeats: int = 7, n: int = 200) -> float:
    """Best of ``repeats`` mean CPU times (process time: the other engineers' load on the
    shared cores inflates wall time, not this) of ``n`` ticks, in microseconds."""
    _run(mod, x, worlds, limits)
    best = math.inf
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(n):
            _run(mod, x, worlds, limits)
        best = min(best, (time.process_time() - t0) / n)
    return best * 1e6


def main(argv: list[str]) -> None:
    if "--regenerate" in argv:
        regenerate()
        print(f"wrote {REFERENCE}", file=sys.stderr)
        return
    worlds, limits = _load()
    before = _before_modules()
    if before is not None:
        before_apf, convert = before
        before_worlds = [convert(w) for w in worlds]
    # "after" is follower_command as the follow process calls it (F = 1: the scalar path,
    # _follower_command_one, which tests/test_apf_fast.py holds to the array path's numbers)
    print(f"{'case (one follower_command tick, F = 1)':44s} {'before us':>10s} {'after us':>10s} "
          f"{'speed-up':>9s}  override(sep, esc)")
    for name, x in _timing_cases(worlds, limits):
        after_us = _time(apf, x, worlds, limits)
        cmd = _run(apf, x, worlds, limits)
        flags = f"{bool(cmd.separation_override[0])}, {bool(cmd.escape_override[0])}"
        if before is not None:
            before_us = _time(before_apf, x, before_worlds, limits)
            print(f"{name:44s} {before_us:10.1f} {after_us:10.1f} {before_us / after_us:8.1f}x  {flags}")
        else:
            print(f"{name:44s} {'-':>10s} {after_us:10.1f} {'-':>9s}  {flags}")

if __name__ == "__main__":
    main(sys.argv[1:])


def test_batched_world_query_is_the_per_threat_one():
    """``World.threat_distances_and_normals`` (every threat in one call) gives the bits of
    ``Threat.signed_distance`` / ``Threat.gradient`` threat by threat, buffer and reach included."""
    from mission_planner.world import AAA, Radar, World
    from mission_planner.frames import GeoPoint
    rng = np.random.default_rng(7)
    threats = (Radar("r", (1000.0, 1000.0, 0.0), 600.0), AAA("a", (2500.0, 1200.0, 100.0), 400.0, 900.0),
               Radar("raised", (1800.0, 2600.0, 300.0), 500.0), AAA("b", (400.0, 2500.0, 0.0), 300.0, 2000.0))
    for buffer in (0.0, 150.0):
        w = World((4000.0, 4000.0, 3000.0), threats, GeoPoint(0.0, 0.0, 0.0), buffer)
        p = rng.uniform([-500.0, -500.0, -200.0], [4500.0, 4500.0, 3000.0], size=(400, 3))
        p[:50] = np.asarray(threats[0].center) + rng.normal(scale=1.0, size=(50, 3))   # at a centre
        d, nrm = w.threat_distances_and_normals(p, reach=700.0)
        for k, t in enumerate(threats):
            np.testing.assert_array_equal(d[:, k], t.signed_distance(p) - buffer)
            near = d[:, k] <= 700.0
            assert near.any() and (~near).any()
            np.testing.assert_array_equal(nrm[near, k], t.gradient(p[near]))
            assert not nrm[~near, k].any()
        np.testing.assert_array_equal(w.threat_distances(p), d)
