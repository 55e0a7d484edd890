"""The follower's artificial potential field (paper section 2), pure and vectorised.

Everything here takes and returns numpy arrays in local ENU metres (x east, y north, z up) and
knows nothing of MAVLink: the ``follow`` process converts telemetry (``frames``) and calls
:func:`follower_command` once per tick; the offline study (``formation``) calls the same
function for all followers at once.

Readings of the paper (docs/paper.md, "The APF follower"):

* **Ideal position** ``P_ideal = P_lead + R . Delta`` with ``Delta`` in the leader's body frame
  (x right, y forward, z up). The leader's heading is its ENU *azimuth* psi (counter-clockwise
  from east; MAVLink ``ATTITUDE.yaw`` goes through ``frames.ned_yaw_to_enu_azimuth``). The
  paper's ``R_Yaw`` maps body y to north at theta_yaw = 0, so theta_yaw = psi - pi/2: forward is
  (cos psi, sin psi, 0) and right is (sin psi, -cos psi, 0). We use the geometric
  ``R_Yaw . R_Pitch`` (pitch about the body's lateral axis); the paper's printed
  ``R_Pitch . R_Yaw`` (pitch about the *world* x axis) is ``rotation="paper"``.
* **F_formation** ``= k0 (P_ideal - P) / d0``, a constant-magnitude pull, zero within
  ``formation_threshold_m``.
* **F_leader** with the dead band ``d_des +- lambda``: the paper labels the close branch
  "repulsion" and the far one "attraction" but prints ``+c (P_lead - P)/d`` for the close branch,
  which points *at* the leader. We follow the labels (too close: pushed away; too far: pulled
  in); ``leader_as_printed=True`` gives the printed signs. The same law acts between followers
  (desired distance: the distance between their slots).
* **F_threat** ``= m (P - P_threat) / d`` within ``d <= r + Delta R``. "d" is the signed
  distance to the threat *surface* (``World.threat_distances``, negative inside) and the
  direction is the surface's outward normal (``Threat.gradient``): for a radar that is exactly
  the paper's radial ``(P - centre)/|P - centre|``; for a cylinder the surface normal is the
  geometric reading of "away from the threat". Unlike the paper (zero inside) we keep repelling
  inside (docs/paper.md). ``threat_law="smooth"`` replaces the on/off switch by a smoothstep weight that
  rises from 0 at the shell's edge to 1 at the surface.
* **The safety filter** (``threat_law="cbf"``, the default; not in the paper): no threat force
  at all. The wish is the formation's alone (leader feed-forward plus slot correction), and the
  threat barrier below becomes the working constraint: with ``h_i = d_i - cbf_keep_m`` every
  threat within ``cbf_range_m`` must satisfy ``dh_i/dt = n_i . v >= -cbf_alpha h_i`` (a
  control-barrier-function condition: h can only decay exponentially, never cross zero). The
  command is the wish projected onto those half-spaces (the least change of it), clamped to the
  aircraft's reachable set; where the clamp breaks the condition (a head-on approach the turn
  rate cannot undo within the horizon) the priority rule's grid picks the reachable velocity
  closest to it. A follower therefore leaves its slot only where the slot itself comes within
  ``cbf_keep_m`` of a threat, and only as far as that, where the paper's law holds it at the
  500 m shell's edge. The keep distance (240 m) is the 200 m requirement plus what a turning
  fixed wing overshoots; alpha 0.12/s lets the barrier act from ~700 m at cruise speed.

Force to motion (the paper is silent) -- :func:`command_velocity`, the ONE mapping::

    w      = threat weight in [0, 1]   (paper law: 1 while any shell is active, else 0)
    e      = |P_ideal - P|             (slot error)
    v_base = v_lead + (1 - w) * u(F_total - F_threat) * min(k_p * e, v_corr_max)
    n      = u(F_total)                (with m = 1e10: the threat direction inside a shell)
    v_des  = v_base + w * max(0, v_threat - n . v_base) * n

i.e. leader velocity as feed-forward (with ``slot_feedforward``, the default: the slot's own
velocity v_lead + omega z x (P_ideal - P_lead) for the steady part of the leader's turn rate
omega, ``steady_turn_rate``; the follow process and the offline study pass it; where the
leader's plan is known, ``previewed_feedforward``: along the track the slot's velocity averaged
from ``slot_preview_past_s`` back to ``slot_preview_s`` ahead, the course led by
``slot_course_lead_s``), plus a capped
correction along the (attractive) force
proportional to the slot error, plus -- while a shell is active -- a large correction along
the force, sized so that the aircraft moves away from the threat at ``v_threat``: a fixed
``+ v_threat n`` would, head-on, only slow a fixed wing that cannot fly below stall, where
this one turns it away.

then ``v_des`` is clamped to the aircraft's limits (climb/sink, speed range, heading change
within ``g tan(phi_max) / V * turn_horizon_s`` of the current course). Two things have
priority over that clamped wish, in this order:

1. inter-aircraft separation, a hard constraint: every neighbour k must satisfy the barrier
   condition ``n_k . (v - v_k) >= -gamma (d_k - d_safe)`` (n_k the unit vector from k to us,
   d_safe = min_separation + margin, the neighbour assumed to keep its velocity); the
   paper's weak ``c = 0.1`` term alone let followers come within 2-50 m of each other;
2. a threat barrier, the same condition against every threat surface within
   ``threat_barrier_range_m`` (700 m: from there a follower at full speed can still turn away;
   with the "cbf" law: ``cbf_range_m``, ``cbf_keep_m`` and ``cbf_alpha`` instead, ``ApfParams.barrier``):
   ``n_i . v >= -gamma_t (d_i - threat_keep)``, so that no sum of equal-magnitude paper forces
   (in a gap the normals of two threats partly cancel) can drive a follower into one of them;
3. the threat escape: inside a shell the command must keep ``n . v >= min(n . v_des, v_threat)``
   -- the clamp can lose it, e.g. over a radar dome, whose outward normal is nearly vertical
   while the climb is already at its limit: then the aircraft has to turn away instead.

When the clamped wish violates either, the command becomes the velocity that minimises
``1e6 * separation violation + 1e4 * threat-barrier violation + 1e3 * escape deficit
+ |v - v_des|`` over the clamped wish and a
grid of reachable velocities (speed x climb x heading within the limits); while the
separation barrier binds, ``v_des`` gets a push of ``separation_pass_mps`` to the right of the
line of sight (a right-hand passing rule that breaks the nose-to-nose deadlock of two
aircraft that must swap sides).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .floats import rotate3
from .frames import wrap_pi
from .world import World

__all__ = [
    "ApfParams", "Limits", "ApfForces", "ApfCommand", "rotation_matrices", "ideal_positions", "ideal_track",
    "formation_force", "leader_force", "threat_force", "threat_weight", "compute_forces",
    "command_velocity", "follower_command", "heading_and_pitch", "slot_velocities", "G",
    "smooth_turn_rate", "steady_turn_rate", "previewed_slot_velocities", "previewed_feedforward",
    "LeaderPlan", "OneCommand", "follower_command_one", "ideal_position_one", "slot_velocity_one",
    "previewed_slot_velocity_one", "previewed_feedforward_one",
    "THREAT_LAWS",
]

G = 9.80665
#: The threat laws: the paper's on/off shell, a smoothstep shell, and the safety filter.
THREAT_LAWS = ("paper", "smooth", "cbf")


class Limits(Protocol):
    """What the mapping needs of an aircraft (``scenario.AircraftLimits`` satisfies it)."""

    min_speed_mps: float
    max_speed_mps: float
    max_bank_deg: float
    max_climb_mps: float
    max_sink_mps: float


@dataclass(frozen=True)
class ApfParams:
    """Every coefficient of the APF and of the force-to-velocity mapping.

    The first block holds the paper's Table 2 values; the rest is ours (the paper is silent),
    judged with the offline formation study over many leader paths -- the three bundled
    scenarios plus random layouts, e.g.
    ``mission-planner formation scenario1 scenario2 scenario3 --random-layouts 3 --runs 12
    --set v_threat_mps=10`` -- never over one path: ``k_p`` gives an 8.3 s slot-capture time
    constant (0.12 /s: the closed loop's turns on generated layouts, docs/formation.md; the
    offline tables measured with 0.08 and the centred preview window reproduce with ``--set
    k_p=0.08 --set slot_preview_past_s=15``); ``v_corr_max`` < ``v_threat`` so that the threat
    term wins on the shell; ``v_threat = 20`` sits between 10 (more shell toggles) and 30
    (larger formation error, lower minimum distance), which measured alike otherwise.
    ``threat_keep_m`` is a backstop below the 500 m shell, not the working distance (300 m:
    with 250, three followers on scenario 3 came to 187 m, with 300 to 261 m): with the
    paper's law followers ride the shell; ``threat_law="smooth"`` settles nearer (~260-330 m),
    with a third of the formation error and no full-rate turn reversals.
    """

    # --- paper, Table 2 / section 2
    k0: float = 5.0                      # formation attraction gain
    formation_threshold_m: float = 1.0   # F_formation active past this slot error
    c: float = 0.1                       # leader attraction/repulsion gain
    d_des_m: float | None = None         # desired leader distance; None: |Delta| per follower
    lambda_m: float = 30.0               # dead band half width around d_des (paper: unstated)
    m: float = 1e10                      # threat repulsion gain
    delta_r_m: float = 500.0             # threat influence range beyond the surface
    threat_law: str = "cbf"              # "cbf" (safety filter), "smooth" (smoothstep weight) or "paper" (on/off)
    rotation: str = "geometric"          # "geometric" R_Yaw.R_Pitch or "paper" R_Pitch.R_Yaw
    leader_as_printed: bool = False      # the paper's printed F_leader signs (see module doc)
    # --- force -> velocity mapping
    k_p: float = 0.12                    # correction speed per metre of slot error (1/s; docs/formation.md "The last figures on untuned layouts")
    v_corr_max_mps: float = 15.0         # cap of that correction
    v_threat_mps: float = 20.0           # fixed correction while a threat shell is active
    turn_horizon_s: float = 2.0          # heading change allowed = max turn rate x this
    slot_feedforward: bool = True        # feed forward the slot's velocity in a turn (slot_velocities), from the leader's turn rate ...
    slot_feedforward_tau_s: float = 15.0 # ... low-passed with this time constant (smooth_turn_rate; docs/formation.md)
    slot_preview_s: float = 15.0         # with the leader's plan: the slot's speed averaged from now - slot_preview_past_s to now + this (previewed_feedforward); 0: off
    slot_preview_past_s: float = 11.25   # ... the window's past part (docs/formation.md "The last figures on untuned layouts")
    slot_course_lead_s: float = 1.0      # ... and its course turned ahead by the leader's turn over this (the follower's course lag)
    shell_keeps_tangential: bool = False  # in a shell, keep the correction's part along the surface
    escape_tolerance_mps: float = 0.5    # escape speed the clamp may lose before the grid search
    # --- threat barrier (hard constraint, below separation in priority)
    threat_keep_m: float = 300.0         # barrier holds every threat surface at least this far
    threat_gamma: float = 0.2            # allowed approach speed per metre above threat_keep_m (1/s)
    threat_barrier_range_m: float = 700.0  # barrier watches threats this close (>= keep + v_max/gamma)
    # --- the "cbf" law's safety filter (replaces the threat force and the shell escape)
    cbf_keep_m: float = 240.0            # h = surface distance - this; the filter keeps h >= 0
    cbf_alpha: float = 0.12              # ... with dh/dt >= -alpha h (1/s)
    cbf_range_m: float = 1000.0          # threats watched (>= keep + v_max / alpha: beyond, no limit binds)
    # --- separation (hard constraint)
    min_separation_m: float = 50.0       # the requirement
    separation_margin_m: float = 40.0    # barrier keeps d >= min + margin (aircraft lag)
    separation_gamma: float = 0.25       # barrier rate (1/s): allowed closing speed per metre
    separation_pass_mps: float = 10.0    # right-hand passing rule while the barrier binds
    grid_headings: int = 17              # reachable-velocity grid used by the priority rule
    grid_speeds: int = 5
    grid_climbs: int = 5

    def __post_init__(self) -> None:
        if self.threat_law not in THREAT_LAWS:
            raise ValueError(f"threat_law must be one of {', '.join(THREAT_LAWS)}, got {self.threat_law!r}")
        if self.rotation not in ("geometric", "paper"):
            raise ValueError(f"rotation must be 'geometric' or 'paper', got {self.rotation!r}")
        for name in ("k0", "c", "m", "delta_r_m", "k_p", "v_corr_max_mps", "v_threat_mps",
                     "turn_horizon_s", "separation_gamma", "threat_gamma", "cbf_alpha", "cbf_range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ApfParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("slot_preview_s", "slot_preview_past_s", "slot_course_lead_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ApfParams.{name} must be >= 0, got {getattr(self, name)!r}")

    @property
    def barrier(self) -> tuple[float, float, float]:
        """The threat barrier's (keep distance, rate gamma, watched range): the "cbf" law's own
        filter, else the backstop below the paper's shell."""
        if self.threat_law == "cbf":
            return self.cbf_keep_m, self.cbf_alpha, self.cbf_range_m
        return self.threat_keep_m, self.threat_gamma, self.threat_barrier_range_m

    @property
    def separation_target_m(self) -> float:
        """Distance the barrier holds every pair of aircraft at (or beyond)."""
        return self.min_separation_m + self.separation_margin_m


@dataclass
class ApfForces:
    """Force components per follower, ``(F, 3)`` each, plus the threat bookkeeping."""

    ideal: np.ndarray            # P_ideal (F, 3)
    slot_error: np.ndarray       # |P_ideal - P| (F,)
    formation: np.ndarray
    leader: np.ndarray
    neighbours: np.ndarray       # follower-follower (and extra aircraft) leader-style term
    threat: np.ndarray
    threat_weight: np.ndarray    # (F,) in [0, 1]; paper law: 1 inside any shell, else 0
    shell_active: np.ndarray     # (F,) bool: some threat within delta_r
    nearest_threat_m: np.ndarray  # (F,) signed distance to the nearest threat surface
    threat_distances: np.ndarray  # (F, T) signed distance to each threat surface
    threat_normals: np.ndarray    # (F, T, 3) outward normals (zero beyond shell / barrier range)

    @property
    def total(self) -> np.ndarray:
        return self.formation + self.leader + self.neighbours + self.threat


@dataclass
class ApfCommand:
    """What one tick produces: the commanded velocity and everything that went into it."""

    velocity: np.ndarray         # (F, 3) ENU m/s, within the limits
    desired: np.ndarray          # (F, 3) v_lead + correction, before limits/separation
    forces: ApfForces
    separation_override: np.ndarray  # (F,) bool: the priority rule replaced it (separation)
    escape_override: np.ndarray      # (F,) bool: ... for the threat barrier or escape
    min_barrier_slack: np.ndarray    # (F,) worst n.(v - v_k) + gamma (d - d_safe), >= 0 is safe


# ---------------------------------------------------------------------------- geometry
def rotation_matrices(azimuth: np.ndarray | float, pitch: np.ndarray | float = 0.0,
                      rotation: str = "geometric") -> np.ndarray:
    """Body (x right, y forward, z up) -> ENU rotations ``(N, 3, 3)`` for ENU azimuths (rad).

    ``geometric``: R_Yaw(psi - pi/2) . R_Pitch(theta), pitch about the body's lateral axis;
    ``paper``: R_Pitch(theta) . R_Yaw(psi - pi/2), pitch about the world x (east) axis.
    """
    az = np.atleast_1d(np.asarray(azimuth, dtype=float))
    th = np.broadcast_to(np.asarray(pitch, dtype=float), az.shape)
    t = az - np.pi / 2.0               # the paper's theta_yaw: body y points north at 0
    cy, sy, cp, sp = np.cos(t), np.sin(t), np.cos(th), np.sin(th)
    o, z = np.ones_like(t), np.zeros_like(t)
    r_yaw = np.stack([np.stack([cy, -sy, z], -1), np.stack([sy, cy, z], -1),
                      np.stack([z, z, o], -1)], -2)
    r_pitch = np.stack([np.stack([o, z, z], -1), np.stack([z, cp, -sp], -1),
                        np.stack([z, sp, cp], -1)], -2)
    if rotation == "geometric":
        return r_yaw @ r_pitch
    if rotation == "paper":
        return r_pitch @ r_yaw
    raise ValueError(f"rotation must be 'geometric' or 'paper', got {rotation!r}")


def _rotation_rows_from(cy, sy, cp, sp, rotation: str) -> tuple:
    """The rotation's three rows from cos/sin of (azimuth - pi/2) and of pitch: floats, or
    arrays of the same shape (one rotation per sample)."""
    if rotation == "geometric":                     # R_Yaw . R_Pitch
        return (cy, -sy * cp, sy * sp), (sy, cy * cp, -cy * sp), (0.0, sp, cp)
    if rotation == "paper":                         # R_Pitch . R_Yaw
        return (cy, -sy, 0.0), (cp * sy, cp * cy, -sp), (sp * sy, sp * cy, cp)
    raise ValueError(f"rotation must be 'geometric' or 'paper', got {rotation!r}")


def _rotation_rows(azimuth: float, pitch: float, rotation: str) -> tuple:
    """``_rotation``'s nine numbers as three row tuples (no array)."""
    t = float(azimuth) - math.pi / 2.0
    return _rotation_rows_from(math.cos(t), math.sin(t), math.cos(float(pitch)), math.sin(float(pitch)), rotation)


def _rotation(azimuth: float, pitch: float, rotation: str) -> np.ndarray:
    """One rotation of ``rotation_matrices``, in scalar code (the per-tick path)."""
    return np.array(_rotation_rows(azimuth, pitch, rotation))


def ideal_positions(lead_pos: np.ndarray, lead_azimuth: float, lead_pitch: float,
                    offsets: np.ndarray, rotation: str = "geometric") -> np.ndarray:
    """Ideal follower positions ``(F, 3)`` for body-frame offsets ``(F, 3)`` of one leader."""
    r = _rotation(lead_azimuth, lead_pitch, rotation)
    return np.asarray(lead_pos, dtype=float)[None, :] + np.asarray(offsets, dtype=float).reshape(-1, 3) @ r.T


def ideal_track(lead_pos: np.ndarray, lead_azimuth: np.ndarray, lead_pitch: np.ndarray, offset,
                rotation: str = "geometric") -> np.ndarray:
    """``ideal_positions`` of one body-frame ``offset`` (3,) for every sample ``(N, 3)`` of a
    leader's track at once (to ~1e-12 m: the products summed in row order, not BLAS's)."""
    t = np.asarray(lead_azimuth, float) - math.pi / 2.0
    th = np.asarray(lead_pitch, float)
    ox, oy, oz = (float(x) for x in np.asarray(offset, float).reshape(3))
    rows = _rotation_rows_from(np.cos(t), np.sin(t), np.cos(th), np.sin(th), rotation)
    return np.asarray(lead_pos, float) + np.column_stack([r0 * ox + r1 * oy + r2 * oz for r0, r1, r2 in rows])


def ideal_position_one(lead_pos, lead_azimuth: float, lead_pitch: float, offset,
                       rotation: str = "geometric") -> tuple[float, float, float]:
    """``ideal_positions`` of one slot in plain floats (``lead_pos``, ``offset``: 3 floats each):
    the same bits (the product's summation order is BLAS's, ``floats.rotate3``)."""
    lx, ly, lz = lead_pos
    ox, oy, oz = offset
    r0, r1, r2 = _rotation_rows(lead_azimuth, lead_pitch, rotation)
    return (lx + rotate3(ox, oy, oz, *r0), ly + rotate3(ox, oy, oz, *r1), lz + rotate3(ox, oy, oz, *r2))


def heading_and_pitch(velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ENU azimuth (rad, CCW from east) and flight-path angle (rad) of ENU velocities ``(N, 3)``."""
    v = np.atleast_2d(np.asarray(velocity, dtype=float))
    return np.arctan2(v[:, 1], v[:, 0]), np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1]))


# ---------------------------------------------------------------------------- force laws
# The per-tick path runs at F = 1, where numpy's per-call overhead is the whole cost: these
# helpers spell out the ufuncs that np.linalg.norm / np.clip wrap (bit for bit the same).
def _norm(v: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """``np.linalg.norm(v, axis=-1)`` without its dispatch."""
    return np.sqrt(np.add.reduce(v * v, axis=-1, keepdims=keepdims))


def _clip(x: np.ndarray, lo, hi) -> np.ndarray:
    """``np.clip`` (no NaNs here) without its dispatch."""
    return np.minimum(np.maximum(x, lo), hi)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product over the last axis."""
    return np.add.reduce(a * b, axis=-1)


def _rows(x) -> np.ndarray:
    """``np.atleast_2d(np.asarray(x, float))``, free when ``x`` already is such an array (each
    tick passes its arrays down through several public functions)."""
    if type(x) is np.ndarray and x.ndim == 2 and x.dtype == np.float64:
        return x
    return np.atleast_2d(np.asarray(x, float))


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = _norm(v, keepdims=True)
    return np.where(n > 1e-12, v / np.maximum(n, 1e-12), 0.0), n[..., 0]


def formation_force(p: np.ndarray, p_ideal: np.ndarray, params: ApfParams = ApfParams()) -> np.ndarray:
    """F_formation = k0 (P_ideal - P) / d0, zero within the activation threshold. ``(F, 3)``."""
    u, d0 = _unit(np.asarray(p_ideal, float) - np.asarray(p, float))
    return np.where((d0 > params.formation_threshold_m)[:, None], params.k0 * u, 0.0)


def leader_force(p: np.ndarray, p_other: np.ndarray, d_des: np.ndarray | float,
                 params: ApfParams = ApfParams()) -> np.ndarray:
    """The paper's piecewise leader term with the dead band ``d_des +- lambda``, per row.

    ``p`` and ``p_other`` broadcast to ``(..., 3)``; ``d_des`` to ``(...)``. Too close: pushed
    away from ``p_other``; too far: pulled toward it; zero inside the band.
    """
    diff = np.asarray(p_other, float) - np.asarray(p, float)       # follower -> other
    u, d = _unit(diff)
    d_des = np.asarray(d_des, float)             # broadcasts against d
    sign = (d > d_des + params.lambda_m).astype(float)
    sign[d < d_des - params.lambda_m] = -1.0     # the close branch wins, as in the paper's order
    if params.leader_as_printed:
        sign = -sign
    return params.c * sign[..., None] * u


def threat_weight(d: np.ndarray, params: ApfParams = ApfParams()) -> np.ndarray:
    """Per-threat weight in [0, 1] from signed surface distances ``d`` (any shape).

    ``paper``: 1 for d <= delta_r (inside too), else 0. ``smooth``: smoothstep from 0 at
    d = delta_r to 1 at the surface, 1 inside.
    """
    d = np.asarray(d, float)
    if params.threat_law == "paper":
        return (d <= params.delta_r_m).astype(float)
    if params.threat_law == "cbf":         # no force: the safety filter alone keeps the distance
        return np.zeros_like(d)
    x = _clip((params.delta_r_m - d) / params.delta_r_m, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def threat_force(p: np.ndarray, world: World, params: ApfParams = ApfParams()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sum over threats of m * w(d_i) * n_i.

    Returns (force (F, 3), weight (F,) = max_i w_i, distances d (F, T), outward normals
    (F, T, 3), zero beyond the shell or the barrier's range, whichever is larger). ``world``'s own buffer is honoured (pass
    ``world.inflated(0)`` for the bare surfaces, as the study and the follower do: the
    influence range delta_r is the APF's margin, separate from the planning buffer).
    """
    p = _rows(p)
    # Normals out to the barrier's range too: a follower arriving head-on at the shell at
    # 70 m/s is already past what a linear barrier started at 500 m can turn away from.
    reach = max(params.delta_r_m, params.barrier[2])
    d, normals = world.threat_distances_and_normals(p, reach)    # (F, T), (F, T, 3)
    if d.shape[1] == 0:
        return np.zeros_like(p), np.zeros(len(p)), d, normals
    w = threat_weight(d, params)                        # (F, T)
    force = params.m * np.einsum("ft,ftc->fc", w, normals)
    return force, w.max(axis=1), d, normals


def compute_forces(p: np.ndarray, p_lead: np.ndarray, lead_azimuth: float, lead_pitch: float,
                   offsets: np.ndarray, world: World, params: ApfParams = ApfParams(),
                   others_p: np.ndarray | None = None,
                   others_d_des: np.ndarray | None = None) -> ApfForces:
    """All force components for followers at ``p`` ``(F, 3)`` with slots ``offsets`` ``(F, 3)``.

    Followers in one call see each other (leader-style term, desired distance = distance
    between their slots). ``others_p`` ``(M, 3)`` are further aircraft (e.g. followers run by
    other processes) with desired distances ``others_d_des`` ``(F, M)`` (default: the target
    separation, so the term only ever repels).
    """
    p = _rows(p)
    offsets = np.asarray(offsets, float).reshape(-1, 3)
    p_ideal = ideal_positions(p_lead, lead_azimuth, lead_pitch, offsets, params.rotation)
    f_form = formation_force(p, p_ideal, params)
    d_des = _norm(offsets) if params.d_des_m is None else params.d_des_m
    n = len(p)
    lead = np.asarray(p_lead, float).reshape(1, 3)
    have_others = others_p is not None and len(others_p) > 0
    if have_others:
        # The leader and the other aircraft in one call of the same law: (F, 1 + M)
        op = np.asarray(others_p, float).reshape(-1, 3)
        dd = (np.full((n, len(op)), params.separation_target_m) if others_d_des is None
              else np.asarray(others_d_des, float))
        lead_des = (np.full((n, 1), d_des) if np.ndim(d_des) == 0
                    else np.asarray(d_des, float).reshape(n, 1))
        des = np.concatenate([lead_des, dd], axis=1)
        f_all = leader_force(p[:, None, :], np.concatenate([lead, op])[None, :, :], des, params)
        f_lead = f_all[:, 0]
    else:
        f_lead = leader_force(p, lead, d_des, params)
    f_nb = np.zeros_like(p)
    if n > 1:
        slot_d = _norm(offsets[:, None, :] - offsets[None, :, :])
        pair = leader_force(p[:, None, :], p[None, :, :], slot_d, params)   # (F, F, 3)
        pair[np.arange(n), np.arange(n)] = 0.0
        f_nb += pair.sum(axis=1)
    if have_others:
        f_nb += f_all[:, 1:].sum(axis=1)
    f_thr, w, d, normals = threat_force(p, world, params)
    nearest = d.min(axis=1) if d.shape[1] else np.full(n, np.inf)
    return ApfForces(p_ideal, _norm(p_ideal - p), f_form, f_lead, f_nb, f_thr,
                     w, nearest <= params.delta_r_m, nearest, d, normals)


# ---------------------------------------------------------------------------- force -> velocity
def _clamp_to_limits(v_des: np.ndarray, v_now: np.ndarray, limits: Limits,
                     params: ApfParams) -> np.ndarray:
    """Climb/sink, speed range and heading change (max turn rate x horizon) of ``v_des``."""
    vz = _clip(v_des[:, 2], -limits.max_sink_mps, limits.max_climb_mps)
    vx, vy = v_des[:, 0], v_des[:, 1]
    speed = _clip(np.sqrt(vx * vx + vy * vy + vz * vz), limits.min_speed_mps, limits.max_speed_mps)
    vh = np.sqrt(np.maximum(speed ** 2 - vz ** 2, 0.0))
    course = np.arctan2(v_now[:, 1], v_now[:, 0])
    dpsi_max = _max_heading_change(v_now, limits, params)
    want = np.arctan2(vy, vx)
    psi = course + _clip(wrap_pi(want - course), -dpsi_max, dpsi_max)
    out = np.empty_like(v_des)
    out[:, 0] = vh * np.cos(psi)
    out[:, 1] = vh * np.sin(psi)
    out[:, 2] = vz
    return out


def _max_heading_change(v_now: np.ndarray, limits: Limits, params: ApfParams) -> np.ndarray:
    """Heading change (rad) reachable within the turn horizon at the current speed, ``(F,)``."""
    v_cur = np.maximum(_norm(v_now), limits.min_speed_mps)
    return G * math.tan(math.radians(limits.max_bank_deg)) / v_cur * params.turn_horizon_s


def _barrier_geometry(p: np.ndarray, nb_p: np.ndarray, nb_v: np.ndarray, params: ApfParams
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The separation barrier's parts that do not depend on our velocity (once per tick):
    unit vectors neighbour -> us ``(F, M, 3)``, ``n . v_k`` ``(F, M)`` and the allowed rate
    ``-gamma (d - d_safe)`` ``(F, M)``."""
    n, d = _unit(p[:, None, :] - nb_p)
    rhs = -params.separation_gamma * (d - params.separation_target_m)
    return n, np.einsum("fmc,fmc->fm", n, nb_v), rhs


def _barrier_slack_each(v: np.ndarray, geom: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """n.(v - v_k) + gamma (d - d_safe) per neighbour; v ``(F, K, 3)`` -> ``(F, K, M)``."""
    n, n_vk, rhs = geom
    opening = np.einsum("fmc,fkc->fkm", n, v) - n_vk[:, None, :]
    return opening - rhs[:, None, :]


def _barrier_slack(each: np.ndarray, nb_mask: np.ndarray) -> np.ndarray:
    """min over the masked neighbours of ``_barrier_slack_each`` ``(F, K, M)`` -> ``(F, K)``."""
    return np.where(nb_mask[:, None, :], each, np.inf).min(axis=2)


def _passing_bias(each_now: np.ndarray, geom: tuple[np.ndarray, np.ndarray, np.ndarray],
                  nb_mask: np.ndarray, params: ApfParams) -> np.ndarray:
    """Right-hand passing rule ``(B, 3)``: a push to the right of the line of sight to every
    neighbour whose barrier binds (``each_now`` ``(B, M)``: the command's slack per neighbour).
    Two aircraft that must swap sides are symmetric, and the barrier alone would hold them
    nose to nose; with this one drops back, the other moves up."""
    n = geom[0]                                 # neighbour -> us, i.e. minus the line of sight
    right = np.empty_like(n)                    # line of sight x up
    right[..., 0] = -n[..., 1]
    right[..., 1] = n[..., 0]
    right[..., 2] = 0.0
    binding = (each_now < 0.0) & nb_mask
    u, _ = _unit((right * binding[..., None]).sum(axis=1))
    return params.separation_pass_mps * u


def command_velocity(forces: ApfForces, p: np.ndarray, v_now: np.ndarray, v_lead: np.ndarray,
                     limits: Limits, params: ApfParams = ApfParams(),
                     neighbours_p: np.ndarray | None = None,
                     neighbours_v: np.ndarray | None = None,
                     neighbour_mask: np.ndarray | None = None) -> ApfCommand:
    """The ONE force -> commanded-velocity mapping (see the module docstring).

    ``p``, ``v_now``: followers' positions and ground velocities ``(F, 3)``; ``v_lead`` ``(3,)`` (or per follower ``(F, 3)``: the feed-forward);
    ``neighbours_p``/``_v`` ``(M, 3)``: every aircraft to keep separation from;
    ``neighbour_mask`` ``(F, M)``: which of them apply to which follower (default all; pass
    False where a neighbour row is the follower itself). Returns velocities within the limits.
    """
    p = _rows(p)
    v_now = _rows(v_now)
    n = len(p)
    v_des, u_tot = _desired_velocity(forces, v_lead, params)
    v_cmd = _clamp_to_limits(v_des, v_now, limits, params)

    # Priority rule. The clamp can lose the escape (over a radar dome the outward normal is
    # nearly vertical and the climb is already at its limit) or break separation; then the
    # command becomes the reachable velocity that best satisfies, in this order, the
    # separation barrier, the escape speed, and the APF's wish.
    threat = _ThreatTerms(forces, v_des, u_tot, params)
    sep = _Separation.of(p, v_cmd, neighbours_p, neighbours_v, neighbour_mask, params)
    slack = sep.slack
    sep_override = slack < 0.0
    thr_override = threat.overridden(v_cmd, params) if threat.any_thr else np.zeros(n, bool)
    idx = np.flatnonzero(sep_override | thr_override)
    if len(idx):
        _override_with_reachable(idx, v_cmd, slack, v_des, v_now, sep, threat, limits, params)
    return ApfCommand(v_cmd, v_des, forces, sep_override, thr_override, slack)


def _desired_velocity(forces: ApfForces, v_lead: np.ndarray, params: ApfParams
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """The APF's wish ``(F, 3)``: the leader's velocity plus a capped slot correction along the
    attractive force, and inside a threat shell enough speed along the total force to leave it.
    Returns it with the unit total force ``(F, 3)`` (None when no follower is in a shell)."""
    w = forces.threat_weight[:, None]
    total = forces.total
    u_att, _ = _unit(total - forces.threat)
    corr = u_att * np.minimum(params.k_p * forces.slot_error, params.v_corr_max_mps)[:, None]
    # With no threat weight anywhere (the common case) every w-term below adds exactly zero:
    # skip them (and u_tot, which only they use).
    shell = bool(w.any())
    u_tot = _unit(total)[0] if shell else None
    if shell and params.shell_keeps_tangential:
        # Inside a shell the threat owns the normal direction; the formation correction keeps
        # its part along the surface, so a follower riding the shell still catches up.
        tang = corr - np.einsum("ij,ij->i", corr, u_tot)[:, None] * u_tot
        base = np.asarray(v_lead, float).reshape(-1, 3) + (1.0 - w) * corr + w * tang
    else:
        base = np.asarray(v_lead, float).reshape(-1, 3) + (1.0 - w) * corr
    if not shell:
        return base, None
    # Escape: enough speed along the force to leave the shell at v_threat. Adding a fixed
    # vector instead fails head-on (v_lead - 20 n is just a slower approach for a fixed
    # wing that cannot fly below stall); this turns the aircraft away.
    escape = np.maximum(params.v_threat_mps - np.einsum("ij,ij->i", u_tot, base), 0.0)[:, None]
    return base + w * escape * u_tot, u_tot


class _ThreatTerms:
    """The priority rule's threat side, measured on candidate velocities ``v`` ``(B, K, 3)`` of
    followers ``rows``: the escape deficit (speed along the force short of the escape speed,
    inside a shell) and the threat barrier's violation (n_i . v >= -gamma_t (d_i - keep) for
    every threat within the barrier range)."""

    def __init__(self, forces: ApfForces, v_des: np.ndarray, u_tot: np.ndarray | None,
                 params: ApfParams) -> None:
        self.u_tot = u_tot
        self.keep, self.gamma, reach = params.barrier
        if u_tot is not None:
            self.esc_need = np.where(forces.threat_weight > 0.0,
                                     np.minimum(np.einsum("ij,ij->i", u_tot, v_des), params.v_threat_mps),
                                     -np.inf)
        self.thr_d = forces.threat_distances
        self.thr_n = forces.threat_normals
        self.thr_on = self.thr_d <= reach
        self.any_thr = bool(self.thr_on.any())
        if self.any_thr:
            self.thr_on &= _norm(self.thr_n) > 0.0
            self.any_thr = bool(self.thr_on.any())

    def escape_deficit(self, v: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``(B, K)``, >= 0."""
        if self.u_tot is None:                           # esc_need would be -inf everywhere
            return np.zeros(v.shape[:2])
        got = np.einsum("bkc,bc->bk", v, self.u_tot[rows])
        return np.maximum(self.esc_need[rows][:, None] - got, 0.0)

    def violation(self, v: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``(B, K)``, >= 0: the worst threat barrier's shortfall."""
        if not self.any_thr:                             # the common case: no shell nearby
            return np.zeros(v.shape[:2])
        rate = np.einsum("bkc,btc->bkt", v, self.thr_n[rows])
        need = -self.gamma * (self.thr_d[rows] - self.keep)
        viol = np.maximum(need[:, None, :] - rate, 0.0) * self.thr_on[rows][:, None, :]   # >= 0: off -> 0
        return viol.max(axis=2)

    def projected(self, v: np.ndarray, rows: np.ndarray, passes: int = 4) -> np.ndarray:
        """``v`` ``(B, 3)`` projected onto the barrier's half-spaces n_i . v >= -gamma (d_i - keep)
        (cyclic projection; exact for one active threat): the safety filter's least change of
        the wish, before the aircraft's limits."""
        out = np.array(v, float)
        if not self.any_thr:
            return out
        n = self.thr_n[rows]                                             # (B, T, 3)
        need = -self.gamma * (self.thr_d[rows] - self.keep)              # (B, T)
        on = self.thr_on[rows]
        nn = np.maximum(np.einsum("btc,btc->bt", n, n), 1e-12)
        for _ in range(passes):
            for t in range(n.shape[1]):
                short = np.maximum(need[:, t] - np.einsum("bc,bc->b", out, n[:, t]), 0.0) * on[:, t]
                out += (short / nn[:, t])[:, None] * n[:, t]
        return out

    def overridden(self, v_cmd: np.ndarray, params: ApfParams) -> np.ndarray:
        """``(F,)``: the clamped command breaks the threat barrier or loses the escape."""
        one, rows = v_cmd[:, None, :], np.arange(len(v_cmd))
        return ((self.violation(one, rows)[:, 0] > 0.0)
                | (self.escape_deficit(one, rows)[:, 0] > params.escape_tolerance_mps))


class _Separation:
    """The separation barrier against the neighbours, and the clamped command's slack."""

    def __init__(self, geom, mask, each_now, slack: np.ndarray) -> None:
        self.geom, self.mask, self.each_now, self.slack = geom, mask, each_now, slack

    @property
    def have(self) -> bool:
        return self.geom is not None

    @classmethod
    def of(cls, p: np.ndarray, v_cmd: np.ndarray, neighbours_p, neighbours_v, neighbour_mask,
           params: ApfParams) -> "_Separation":
        n = len(p)
        if neighbours_p is None or len(neighbours_p) == 0:
            return cls(None, None, None, np.full(n, np.inf))
        nb_p = np.asarray(neighbours_p, float).reshape(1, -1, 3)
        nb_v = np.asarray(neighbours_v, float).reshape(1, -1, 3)
        if n > 1:
            nb_p = np.broadcast_to(nb_p, (n,) + nb_p.shape[1:])
            nb_v = np.broadcast_to(nb_v, nb_p.shape)
        nb_mask = (np.ones(nb_p.shape[:2], bool) if neighbour_mask is None
                   else np.asarray(neighbour_mask, bool))
        geom = _barrier_geometry(p, nb_p, nb_v, params)
        each_now = _barrier_slack_each(v_cmd[:, None, :], geom)          # (F, 1, M)
        return cls(geom, nb_mask, each_now, _barrier_slack(each_now, nb_mask)[:, 0])


def _override_with_reachable(idx: np.ndarray, v_cmd: np.ndarray, slack: np.ndarray,
                             v_des: np.ndarray, v_now: np.ndarray, sep: _Separation,
                             threat: _ThreatTerms, limits: Limits, params: ApfParams) -> None:
    """For followers ``idx``: replace the command (and its slack, in place) by the reachable
    velocity scoring best on separation, then threat barrier, then escape, then closeness to
    the APF's wish (nudged by the passing rule)."""
    parts = [v_cmd[idx][:, None, :]]
    if threat.any_thr:
        # the filter's least change of the wish, within the limits: usually the best candidate,
        # the grid only where the clamp breaks the projection (turn rate, stall speed)
        proj = _clamp_to_limits(threat.projected(v_des[idx], idx), v_now[idx], limits, params)
        parts.append(proj[:, None, :])
    parts.append(_reachable_grid(v_now[idx], limits, params))
    cand = np.concatenate(parts, axis=1)
    if sep.have:
        g_idx = tuple(g[idx] for g in sep.geom)
        s = _barrier_slack(_barrier_slack_each(cand, g_idx), sep.mask[idx])
    else:
        s = np.full(cand.shape[:2], np.inf)
    target = v_des[idx]
    if sep.have and params.separation_pass_mps > 0:
        target = target + _passing_bias(sep.each_now[idx, 0], g_idx, sep.mask[idx], params)
    cost = _norm(cand - target[:, None, :])
    score = (1e6 * np.maximum(-s, 0.0) + 1e4 * threat.violation(cand, idx)
             + 1e3 * threat.escape_deficit(cand, idx) + cost)
    best = score.argmin(axis=1)
    rows = np.arange(len(idx))
    v_cmd[idx] = cand[rows, best]
    slack[idx] = s[rows, best]


def _reachable_grid(v_now: np.ndarray, limits: Limits, params: ApfParams) -> np.ndarray:
    """Velocities ``(B, K, 3)`` reachable within the turn horizon: heading x speed x climb grid."""
    course = np.arctan2(v_now[:, 1], v_now[:, 0])
    dpsi_max = _max_heading_change(v_now, limits, params)
    h, P, C, vh = _grid_constants(limits.min_speed_mps, limits.max_speed_mps, limits.max_sink_mps,
                                  limits.max_climb_mps, params.grid_headings, params.grid_speeds,
                                  params.grid_climbs)
    psi = course[:, None] + dpsi_max[:, None] * h[None, :]                     # (B, H)
    ang = psi[:, P]                                                            # (B, K)
    out = np.empty(ang.shape + (3,))
    out[..., 0] = vh * np.cos(ang)
    out[..., 1] = vh * np.sin(ang)
    out[..., 2] = C
    return out


@functools.lru_cache(maxsize=64)
def _grid_constants(v_min: float, v_max: float, sink: float, climb: float, n_h: int, n_s: int,
                    n_c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The grid's fixed part (per aircraft and parameters, not per tick): heading fractions
    ``(H,)``, heading index, climb and horizontal speed per candidate ``(K,)``."""
    h = np.linspace(-1.0, 1.0, n_h)
    speeds = np.linspace(v_min, v_max, n_s)
    climbs = np.linspace(-sink, climb, n_c)
    P, S, C = np.meshgrid(np.arange(n_h), speeds, climbs, indexing="ij")
    P, S, C = P.ravel(), S.ravel(), C.ravel()
    vh = np.sqrt(np.maximum(S ** 2 - C ** 2, 0.0))
    for arr in (h, P, C, vh):
        arr.setflags(write=False)
    return h, P, C, vh


def slot_velocities(lead_v: np.ndarray, ideal: np.ndarray, lead_p: np.ndarray,
                    lead_turn_rate: float) -> np.ndarray:
    """Velocities ``(F, 3)`` of the slots ``ideal`` of a leader turning at ``lead_turn_rate``
    (rad/s, ENU azimuth rate): v_lead + omega z x (P_ideal - P_lead). In a steady turn a slot
    moves faster (outside) or slower (inside) than the leader; with the leader's velocity as the
    feed-forward the slot correction has to make up the difference from the slot error, a
    steady lag of |omega| |Delta| / k_p (~120 m for a 210 m slot in a 1.3 km orbit)."""
    if type(ideal) is np.ndarray and ideal.shape == (1, 3):
        # one slot (every tick of the follow process): the same operations in plain floats
        ix, iy, _ = ideal[0].tolist()
        lx, ly, _ = np.asarray(lead_p, float).tolist()
        vx, vy, vz = np.asarray(lead_v, float).tolist()
        return np.array([(vx - lead_turn_rate * (iy - ly), vy + lead_turn_rate * (ix - lx), vz)])
    r = np.asarray(ideal, float) - np.asarray(lead_p, float)[None, :]
    out = np.repeat(np.asarray(lead_v, float)[None, :], len(r), axis=0)
    out[:, 0] -= lead_turn_rate * r[:, 1]
    out[:, 1] += lead_turn_rate * r[:, 0]
    return out


def slot_velocity_one(lead_v, ideal, lead_p, lead_turn_rate: float) -> tuple[float, float, float]:
    """``slot_velocities`` of one slot in plain floats (3 floats each in)."""
    vx, vy, vz = lead_v
    return (vx - lead_turn_rate * (ideal[1] - lead_p[1]), vy + lead_turn_rate * (ideal[0] - lead_p[0]), vz)


def smooth_turn_rate(previous: float, rate: float, dt_s: float, tau_s: float) -> float:
    """One step of the first-order low-pass (time constant ``tau_s``, step ``dt_s``) that the
    slot feed-forward reads the leader's turn rate through. A slot beside or behind a turning
    leader swings with the rigid formation at once, faster than a follower can roll into it:
    fed forward raw, every short turn and every chord of an arc flown as waypoints (the turn
    rate dips between them) shook the followers; filtered, a steady turn (the form-up orbit,
    the fillets of the leader's path) is still fed forward in full after a few ``tau_s``."""
    if tau_s <= 0.0:
        return float(rate)
    a = 1.0 - math.exp(-dt_s / tau_s)
    return float(previous + a * (rate - previous))


def steady_turn_rate(rate: float, lowpassed: float) -> float:
    """The part of the leader's turn rate that the slot feed-forward uses: the smaller of the
    raw and the low-passed rate (``smooth_turn_rate``) when they agree in sign, else 0. In a
    steady turn both are the turn rate; at a turn's start the low-passed one is still small and
    at its end the raw one is already 0, so a short turn (a few seconds: the follower is still
    rolling into it when it ends) feeds nothing forward -- fed forward, it threw the slots
    beside the leader 40-50 m off (docs/formation.md)."""
    if rate * lowpassed <= 0.0:
        return 0.0
    return float(math.copysign(min(abs(rate), abs(lowpassed)), rate))


def previewed_slot_velocities(past_p: np.ndarray, past_azimuth: float, ahead_p: np.ndarray,
                              ahead_azimuth: float, span_s: float, offsets: np.ndarray,
                              lead_v: np.ndarray, rotation: str = "geometric") -> np.ndarray:
    """The slots' horizontal velocities ``(F, 3)`` averaged over a window around now: the rigid
    slot where the leader will be (``ahead_*``, from its plan) minus where it was (``past_*``,
    from its track), over the ``span_s`` between them; the vertical part is the leader's
    (``lead_v``). The slot's own velocity jumps where a turn starts or ends (an outside slot
    300 m out flies 5-10 m/s faster than the leader in a 1 deg/s turn), and a follower whose
    airspeed slews at ~1 m/s^2 lags every such jump and then overshoots; fed this average it
    starts to change speed and heading half a window early and ends half a window late, so
    that the slot's jump becomes a ramp it can fly (docs/formation.md)."""
    a = ideal_positions(ahead_p, ahead_azimuth, 0.0, offsets, rotation)
    b = ideal_positions(past_p, past_azimuth, 0.0, offsets, rotation)
    out = (a - b) / float(span_s)
    out[:, 2] = float(np.asarray(lead_v, float).reshape(3)[2])
    return out


def previewed_feedforward(previewed: np.ndarray, steady: np.ndarray, lead_azimuth: float,
                          heading_rate: float, lead_s: float) -> np.ndarray:
    """The slot feed-forward ``(F, 3)`` of a follower that knows the leader's plan: along the
    leader's heading the previewed slot velocity (``previewed_slot_velocities``: the speed
    change of a turn's start or end spread over the window), across it the steady-turn one
    (``steady``: ``slot_velocities`` at ``steady_turn_rate``, or the leader's velocity); then
    the horizontal part turned by ``heading_rate * lead_s`` (rad/s: the leader's heading change
    over the window), the course lag of the follower's own guidance (~1.5 s measured in the
    SITL's turns) that otherwise leaves it outside its slot in every turn. Averaged across the
    track as well, the slots swung outside in the turns (docs/formation.md)."""
    prev = np.asarray(previewed, float).reshape(-1, 3)
    out = np.array(steady, float).reshape(-1, 3)
    fx, fy = math.cos(lead_azimuth), math.sin(lead_azimuth)
    d = (prev[:, 0] - out[:, 0]) * fx + (prev[:, 1] - out[:, 1]) * fy
    out[:, 0] += d * fx
    out[:, 1] += d * fy
    a = heading_rate * lead_s
    if a != 0.0:
        c, s_ = math.cos(a), math.sin(a)
        x, y = out[:, 0].copy(), out[:, 1].copy()
        out[:, 0], out[:, 1] = c * x - s_ * y, s_ * x + c * y
    return out


def previewed_slot_velocity_one(past_x: float, past_y: float, past_azimuth: float, ahead_x: float,
                                ahead_y: float, ahead_azimuth: float, span_s: float, offset,
                                lead_vz: float, rotation: str = "geometric") -> tuple[float, float, float]:
    """``previewed_slot_velocities`` of one slot in plain floats (the past and the ahead points
    at height 0, as the follower passes them; ``lead_vz``: the leader's vertical speed)."""
    ox, oy, oz = offset
    # ideal_position_one's x and y (its z is not used here)
    r0, r1, _ = _rotation_rows(ahead_azimuth, 0.0, rotation)
    ax, ay = ahead_x + rotate3(ox, oy, oz, *r0), ahead_y + rotate3(ox, oy, oz, *r1)
    r0, r1, _ = _rotation_rows(past_azimuth, 0.0, rotation)
    bx, by = past_x + rotate3(ox, oy, oz, *r0), past_y + rotate3(ox, oy, oz, *r1)
    span = float(span_s)
    return (ax - bx) / span, (ay - by) / span, float(lead_vz)


def previewed_feedforward_one(previewed, steady, lead_azimuth: float, heading_rate: float,
                              lead_s: float) -> tuple[float, float, float]:
    """``previewed_feedforward`` of one slot in plain floats (3 floats each in)."""
    ox, oy, oz = steady
    fx, fy = math.cos(lead_azimuth), math.sin(lead_azimuth)
    d = (previewed[0] - ox) * fx + (previewed[1] - oy) * fy
    ox += d * fx
    oy += d * fy
    a = heading_rate * lead_s
    if a != 0.0:
        c, s_ = math.cos(a), math.sin(a)
        ox, oy = c * ox - s_ * oy, s_ * ox + c * oy
    return ox, oy, float(oz)


class LeaderPlan:
    """The leader's mission as the slot preview reads it (pure geometry, ENU metres).

    ``runs``: lists of consecutive path waypoints, each ``(seq, x, y)`` with ``seq`` the item
    number the leader's autopilot reports as MISSION_CURRENT while flying *to* it; any item
    without a path position (a loiter's centre, a speed change, the takeoff) ends a run. The
    leader is placed on the run that holds its current item: a leader whose current item is in
    no run (in a loiter, or flying a mission that has replaced this one) gets no preview.
    """

    def __init__(self, runs: list[list[tuple[int, float, float]]]) -> None:
        self.runs = [[(int(q), float(x), float(y)) for q, x, y in run] for run in runs if len(run) >= 2]
        self._where = {q: (r, i) for r, run in enumerate(self.runs) for i, (q, _, _) in enumerate(run)}

    def __bool__(self) -> bool:
        return bool(self.runs)

    def ahead(self, x: float, y: float, current_seq: int, distance_m: float,
              max_offset_m: float = 150.0) -> tuple[float, float, float] | None:
        """Where the leader at ``(x, y)``, flying to item ``current_seq``, will be after
        ``distance_m`` more along its plan: ``(x, y, azimuth)`` (azimuth: ENU, of the plan's leg
        there), the leader's present offset across its leg carried along; None where the plan
        does not tell (item in no run, or the leader more than ``max_offset_m`` off its legs)."""
        at = self._where.get(int(current_seq))
        if at is None:
            return None
        run = self.runs[at[0]]
        j = at[1]
        best = None
        # the leg to the current item and the two after it: MISSION_CURRENT comes at ~1 Hz and
        # an autopilot switches items before it reaches them
        for i in range(max(j - 1, 0), min(j + 2, len(run) - 1)):
            _, ax, ay = run[i]
            _, bx, by = run[i + 1]
            dx, dy = bx - ax, by - ay
            ll = dx * dx + dy * dy
            if ll <= 1e-9:
                continue
            t = ((x - ax) * dx + (y - ay) * dy) / ll
            if j == 0 and i == 0 and t < 0.0:
                best = (0.0, -1, 0.0, 0.0)         # still on the way to the run's first point
                break
            tc = min(max(t, 0.0), 1.0)
            px, py = ax + tc * dx, ay + tc * dy
            d = math.hypot(x - px, y - py)
            if best is None or d < best[0]:
                length = math.sqrt(ll)
                # signed offset to the left of the leg
                best = (d, i, tc, ((x - ax) * -dy + (y - ay) * dx) / length)
        if best is None or best[0] > max_offset_m:
            return None
        _, i, tc, lateral = best
        if i < 0:                                   # the leg from here to the run's first point
            legs = [(x, y)] + [(px, py) for _, px, py in run]
            i, tc, lateral = 0, 0.0, 0.0
        else:
            legs = [(px, py) for _, px, py in run]
        left = distance_m
        k = i
        sx = legs[k][0] + tc * (legs[k + 1][0] - legs[k][0])
        sy = legs[k][1] + tc * (legs[k + 1][1] - legs[k][1])
        while True:
            ex, ey = legs[k + 1]
            seg = math.hypot(ex - sx, ey - sy)
            if seg >= left or k + 2 >= len(legs):
                # past the run's end: straight on along its last leg
                dx, dy = legs[k + 1][0] - legs[k][0], legs[k + 1][1] - legs[k][1]
                n = math.hypot(dx, dy)
                ux, uy = (dx / n, dy / n) if n > 1e-9 else (0.0, 0.0)
                qx, qy = sx + ux * left, sy + uy * left
                return qx - uy * lateral, qy + ux * lateral, math.atan2(dy, dx)
            left -= seg
            sx, sy = ex, ey
            k += 1


def follower_command(p: np.ndarray, v: np.ndarray, lead_p: np.ndarray, lead_v: np.ndarray,
                     lead_azimuth: float, lead_pitch: float, offsets: np.ndarray, world: World,
                     limits: Limits, params: ApfParams = ApfParams(),
                     others_p: np.ndarray | None = None,
                     others_v: np.ndarray | None = None,
                     lead_turn_rate: float = 0.0,
                     slot_velocity: np.ndarray | None = None) -> ApfCommand:
    """One APF tick for followers ``(F, 3)``: forces, then the velocity mapping.

    This is what the ``follow`` process calls each tick (F = 1) and what the offline study
    calls for all its followers. ``world`` should hold the bare threats (``inflated(0)``).
    ``lead_azimuth`` is ENU (``frames.ned_yaw_to_enu_azimuth(ATTITUDE.yaw)``); ``lead_pitch``
    nose-up positive (rad). The leader, the other followers of this call and ``others_*``
    ``(M, 3)`` are all kept at the separation target. ``lead_turn_rate`` (rad/s, ENU azimuth
    rate; ``Vehicle.turn_rate_enu``): the feed-forward is each slot's velocity
    (``slot_velocities``), not the leader's; 0 gives the leader's. ``slot_velocity`` ``(F, 3)``,
    where the leader's plan is known (``previewed_slot_velocities``), is that feed-forward
    itself and takes the place of the turn rate's.
    """
    p = _rows(p)
    v = _rows(v)
    lead_p = np.asarray(lead_p, float)
    lead_v = np.asarray(lead_v, float)
    if len(p) == 1 and np.size(offsets) == 3:
        return _follower_command_one(p, v, lead_p, lead_v, lead_azimuth, lead_pitch, offsets, world,
                                     limits, params, others_p, others_v, lead_turn_rate, slot_velocity)
    return _follower_command_arrays(p, v, lead_p, lead_v, lead_azimuth, lead_pitch, offsets, world,
                                    limits, params, others_p, others_v, lead_turn_rate, slot_velocity)


def _feedforward(lead_v: np.ndarray, ideal: np.ndarray, lead_p: np.ndarray, lead_turn_rate: float,
                 slot_velocity: np.ndarray | None, params: ApfParams) -> np.ndarray:
    """The wish's feed-forward: the previewed slot velocity where given, else the slot's velocity
    at the (steady) turn rate, else the leader's own."""
    if not params.slot_feedforward:
        return lead_v
    if slot_velocity is not None:
        return np.asarray(slot_velocity, float).reshape(-1, 3)
    if lead_turn_rate != 0.0:
        return slot_velocities(lead_v, ideal, lead_p, lead_turn_rate)
    return lead_v


def _neighbours(p: np.ndarray, v: np.ndarray, lead_p: np.ndarray, lead_v: np.ndarray,
                others_p: np.ndarray | None, others_v: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities of everything a follower keeps its separation from: the leader
    (row 0), the followers themselves (rows 1..F), then the other aircraft."""
    nb_p = [lead_p[None, :], p]
    nb_v = [lead_v[None, :], v]
    if others_p is not None and len(others_p):
        nb_p.append(np.asarray(others_p, float).reshape(-1, 3))
        nb_v.append(np.asarray(others_v, float).reshape(-1, 3))
    return np.concatenate(nb_p), np.concatenate(nb_v)


def _follower_command_arrays(p: np.ndarray, v: np.ndarray, lead_p: np.ndarray, lead_v: np.ndarray,
                             lead_azimuth: float, lead_pitch: float, offsets: np.ndarray,
                             world: World, limits: Limits, params: ApfParams,
                             others_p: np.ndarray | None, others_v: np.ndarray | None,
                             lead_turn_rate: float, slot_velocity: np.ndarray | None = None) -> ApfCommand:
    """``follower_command`` in array code, any number of followers: the reference (the
    offline study's batched path; ``_follower_command_one`` must give its numbers)."""
    forces = compute_forces(p, lead_p, lead_azimuth, lead_pitch, offsets, world, params, others_p)
    nb_p, nb_v = _neighbours(p, v, lead_p, lead_v, others_p, others_v)
    mask = np.ones((len(p), len(nb_p)), bool)
    mask[np.arange(len(p)), 1 + np.arange(len(p))] = False        # a follower is not its own neighbour
    v_ff = _feedforward(lead_v, forces.ideal, lead_p, lead_turn_rate, slot_velocity, params)
    return command_velocity(forces, p, v, v_ff, limits, params, nb_p, nb_v, mask)



# ---------------------------------------------------------------------------- one follower, scalar
# The follow process calls follower_command for ONE follower every tick, where numpy's per-call
# overhead on 3-element arrays is nearly the whole cost. This is the same computation in plain
# floats, operation for operation in the reference's order (so that the two give the same bits:
# a 3-term dot product is summed (x0 y0 + x2 y2) + x1 y1 as numpy's einsum does here, a norm
# (x0 x0 + x1 x1) + x2 x2 as add.reduce does; arctan2 goes through numpy, whose result differs
# from math.atan2 in the last bit now and then). What has its own array code in the reference
# -- the slot (a BLAS product), the threat query and threat force (World's geometry) -- is
# called as is. The rare ticks where the priority rule overrides the clamped wish, and any tick
# inside a threat shell (the paper's and the smooth law), go through the array path as a whole.
# ``tests/test_apf_fast.py`` compares both on random states.
def _unit3(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """``_unit`` of one vector: (ux, uy, uz, norm)."""
    n = math.sqrt(x * x + y * y + z * z)
    if n > 1e-12:
        return x / n, y / n, z / n, n
    return 0.0, 0.0, 0.0, n


def _leader_term(px: float, py: float, pz: float, q, d_des: float, params: ApfParams
                 ) -> tuple[float, float, float]:
    """``leader_force`` of one pair (q: the other aircraft's position, three floats)."""
    ux, uy, uz, d = _unit3(q[0] - px, q[1] - py, q[2] - pz)
    sign = 1.0 if d > d_des + params.lambda_m else 0.0
    if d < d_des - params.lambda_m:
        sign = -1.0
    if params.leader_as_printed:
        sign = -sign
    k = params.c * sign
    return k * ux, k * uy, k * uz


class OneCommand:
    """``ApfCommand`` of one follower in plain floats (``follower_command_one``): the vectors as
    3-tuples, the per-follower numbers as floats and bools, the threat query as lists."""

    __slots__ = ("velocity", "desired", "ideal", "slot_error", "formation", "leader", "neighbours",
                 "threat", "threat_weight", "shell_active", "nearest_threat_m", "threat_distances",
                 "threat_normals", "separation_override", "escape_override", "min_barrier_slack", "_array")

    def __init__(self, velocity, desired, ideal, slot_error: float, formation, leader, neighbours,
                 threat, threat_weight: float, shell_active: bool, nearest_threat_m: float,
                 threat_distances: list, threat_normals: list, separation_override: bool,
                 escape_override: bool, min_barrier_slack: float, array: ApfCommand | None = None) -> None:
        self.velocity, self.desired, self.ideal, self.slot_error = velocity, desired, ideal, slot_error
        self.formation, self.leader, self.neighbours, self.threat = formation, leader, neighbours, threat
        self.threat_weight, self.shell_active, self.nearest_threat_m = threat_weight, shell_active, nearest_threat_m
        self.threat_distances, self.threat_normals = threat_distances, threat_normals
        self.separation_override, self.escape_override = separation_override, escape_override
        self.min_barrier_slack = min_barrier_slack
        self._array = array

    @classmethod
    def of(cls, cmd: ApfCommand) -> "OneCommand":
        """Row 0 of an array result (the rare ticks the array code decides)."""
        f = cmd.forces
        return cls(tuple(cmd.velocity[0].tolist()), tuple(cmd.desired[0].tolist()), tuple(f.ideal[0].tolist()),
                   float(f.slot_error[0]), tuple(f.formation[0].tolist()), tuple(f.leader[0].tolist()),
                   tuple(f.neighbours[0].tolist()), tuple(f.threat[0].tolist()), float(f.threat_weight[0]),
                   bool(f.shell_active[0]), float(f.nearest_threat_m[0]), f.threat_distances[0].tolist(),
                   [tuple(n) for n in f.threat_normals[0].tolist()], bool(cmd.separation_override[0]),
                   bool(cmd.escape_override[0]), float(cmd.min_barrier_slack[0]), cmd)

    def forces_array(self) -> ApfForces:
        """The forces as ``ApfForces`` of one follower."""
        if self._array is not None:
            return self._array.forces
        if self.threat_distances:
            d, normals = np.array([self.threat_distances]), np.array([self.threat_normals])
        else:
            d, normals = np.full((1, 0), np.inf), np.zeros((1, 0, 3))
        return ApfForces(np.array([self.ideal]), np.array([self.slot_error]), np.array([self.formation]),
                         np.array([self.leader]), np.array([self.neighbours]), np.array([self.threat]),
                         np.array([self.threat_weight]), np.array([self.shell_active]),
                         np.array([self.nearest_threat_m]), d, normals)

    def to_array(self) -> ApfCommand:
        """The same result as ``ApfCommand`` (F = 1)."""
        if self._array is not None:
            return self._array
        return ApfCommand(np.array([self.velocity]), np.array([self.desired]), self.forces_array(),
                          np.array([self.separation_override]), np.array([self.escape_override]),
                          np.array([self.min_barrier_slack]))


def _one_arrays(p, v, lead_p, lead_v, offset, others_p, others_v):
    """One follower's float inputs as the array code takes them."""
    op = np.array(others_p, float).reshape(-1, 3) if len(others_p) else None
    ov = np.array(others_v, float).reshape(-1, 3) if len(others_p) else None
    return (np.array([p], float), np.array([v], float), np.array(lead_p, float), np.array(lead_v, float),
            np.array([offset], float), op, ov)


def follower_command_one(p, v, lead_p, lead_v, lead_azimuth: float, lead_pitch: float, offset,
                         world: World, limits: Limits, params: ApfParams = ApfParams(),
                         others_p=(), others_v=(), lead_turn_rate: float = 0.0,
                         slot_velocity=None, ideal=None) -> OneCommand:
    """``follower_command`` for one follower in plain floats: ``p``, ``v``, ``lead_p``,
    ``lead_v``, ``offset`` (body frame) and ``slot_velocity`` 3 floats each, ``others_p`` /
    ``others_v`` sequences of 3 floats. The same numbers as the array path (operation for
    operation; the rare ticks the priority rule overrides, and ticks inside a shell of the
    paper's or the smooth law, are the array code's). ``ideal``: the slot
    ``ideal_position_one(lead_p, lead_azimuth, lead_pitch, offset, params.rotation)`` where the
    caller has it already (the follower's slot preview needs it too)."""
    px, py, pz = p
    lp = lead_p
    # --- forces (compute_forces at F = 1)
    p_ideal = ideal if ideal is not None else ideal_position_one(lead_p, lead_azimuth, lead_pitch, offset,
                                                                  params.rotation)
    ix, iy, iz = p_ideal
    ux, uy, uz, slot_err = _unit3(ix - px, iy - py, iz - pz)
    if slot_err > params.formation_threshold_m:
        f_form = (params.k0 * ux, params.k0 * uy, params.k0 * uz)
    else:
        f_form = (0.0, 0.0, 0.0)
    if params.d_des_m is None:
        ox, oy, oz = offset
        d_des = math.sqrt(ox * ox + oy * oy + oz * oz)
    else:
        d_des = float(params.d_des_m)
    f_lead = _leader_term(px, py, pz, lp, d_des, params)
    nx = ny = nz = 0.0
    if others_p:
        terms = [_leader_term(px, py, pz, q, params.separation_target_m, params) for q in others_p]
        sx, sy, sz = terms[0]
        for tx, ty, tz in terms[1:]:
            sx, sy, sz = sx + tx, sy + ty, sz + tz
        nx, ny, nz = 0.0 + sx, 0.0 + sy, 0.0 + sz
    # the threats (threat_force): in a shell of the paper's or the smooth law the whole tick is
    # the array path's; the "cbf" law has no threat force
    dl, nl = world.point_distances_and_normals(px, py, pz, max(params.delta_r_m, params.barrier[2]))
    if params.threat_law != "cbf":
        dr = params.delta_r_m
        for dt in dl:
            if (dt <= dr) if params.threat_law == "paper" else (dt < dr):     # a weight > 0
                a = _one_arrays(p, v, lead_p, lead_v, offset, others_p, others_v)
                sv = None if slot_velocity is None else np.array([slot_velocity], float)
                return OneCommand.of(_follower_command_arrays(a[0], a[1], a[2], a[3], lead_azimuth, lead_pitch,
                                                              a[4], world, limits, params, a[5], a[6],
                                                              lead_turn_rate, sv))
    nearest = min(dl) if dl else math.inf
    if not params.slot_feedforward:
        v_ff = lead_v
    elif slot_velocity is not None:
        v_ff = slot_velocity
    elif lead_turn_rate != 0.0:
        v_ff = slot_velocity_one(lead_v, p_ideal, lead_p, lead_turn_rate)
    else:
        v_ff = lead_v
    # --- the wish (_desired_velocity, no shell: F_total - F_threat is the rest, F_threat is 0)
    ax = f_form[0] + f_lead[0] + nx + 0.0 - 0.0
    ay = f_form[1] + f_lead[1] + ny + 0.0 - 0.0
    az = f_form[2] + f_lead[2] + nz + 0.0 - 0.0
    ux, uy, uz, _ = _unit3(ax, ay, az)
    gain = min(params.k_p * slot_err, params.v_corr_max_mps)
    ffx, ffy, ffz = v_ff
    dx, dy, dz = ffx + ux * gain, ffy + uy * gain, ffz + uz * gain
    # --- the clamp (_clamp_to_limits)
    vnx, vny, vnz = v
    cz = min(max(dz, -limits.max_sink_mps), limits.max_climb_mps)
    speed = min(max(math.sqrt(dx * dx + dy * dy + cz * cz), limits.min_speed_mps), limits.max_speed_mps)
    vh = math.sqrt(max(speed * speed - cz * cz, 0.0))
    course = float(_arctan2(vny, vnx))
    v_cur = max(math.sqrt(vnx * vnx + vny * vny + vnz * vnz), limits.min_speed_mps)
    dpsi = G * math.tan(math.radians(limits.max_bank_deg)) / v_cur * params.turn_horizon_s
    want = float(_arctan2(dy, dx))
    turn = (want - course + math.pi) % (2.0 * math.pi) - math.pi
    psi = course + min(max(turn, -dpsi), dpsi)
    cx, cy = vh * math.cos(psi), vh * math.sin(psi)
    out = OneCommand((cx, cy, cz), (dx, dy, dz), p_ideal, slot_err, f_form, f_lead, (nx, ny, nz),
                     (0.0, 0.0, 0.0), 0.0, nearest <= params.delta_r_m, nearest, dl, nl, False, False, math.inf)
    # --- separation slack against the leader and the others (the follower itself is masked)
    slack = math.inf
    gamma, target = params.separation_gamma, params.separation_target_m
    for q, qv in ((lp, lead_v), *zip(others_p, others_v)):
        ex, ey, ez, dist = _unit3(px - q[0], py - q[1], pz - q[2])
        n_vk = (ex * qv[0] + ez * qv[2]) + ey * qv[1]
        rhs = -gamma * (dist - target)
        each = ((ex * cx + ez * cz) + ey * cy) - n_vk - rhs
        if each < slack:
            slack = each
    if slack < 0.0:
        return _one_reference(out, p, v, lead_p, lead_v, v_ff, offset, limits, params, others_p, others_v)
    # --- the threat barrier on the clamped command (_ThreatTerms.overridden, no shell)
    keep, tgamma, reach = params.barrier
    for dt, (qx, qy, qz) in zip(dl, nl):
        if dt <= reach and math.sqrt(qx * qx + qy * qy + qz * qz) > 0.0:
            rate = (cx * qx + cz * qz) + cy * qy
            if -tgamma * (dt - keep) - rate > 0.0:
                return _one_reference(out, p, v, lead_p, lead_v, v_ff, offset, limits, params,
                                      others_p, others_v)
    out.min_barrier_slack = slack
    return out


_arctan2 = np.arctan2       # numpy's ufunc on floats: the array path's bits (math.atan2 differs now and then)


def _one_reference(out: OneCommand, p, v, lead_p, lead_v, v_ff, offset, limits: Limits,
                   params: ApfParams, others_p, others_v) -> OneCommand:
    """The array path's velocity mapping for one follower whose forces (``out``) are known."""
    a = _one_arrays(p, v, lead_p, lead_v, offset, others_p, others_v)
    return OneCommand.of(_reference_command(out.forces_array(), a[0], a[1], a[2], a[3],
                                            np.array([v_ff], float), limits, params, a[5], a[6]))


def _follower_command_one(p: np.ndarray, v: np.ndarray, lead_p: np.ndarray, lead_v: np.ndarray,
                          lead_azimuth: float, lead_pitch: float, offsets: np.ndarray, world: World,
                          limits: Limits, params: ApfParams, others_p: np.ndarray | None,
                          others_v: np.ndarray | None, lead_turn_rate: float,
                          slot_velocity: np.ndarray | None = None) -> ApfCommand:
    """``follower_command`` for one follower (``p``, ``v`` ``(1, 3)``): ``follower_command_one``
    on the arrays' numbers, as an ``ApfCommand``."""
    have = others_p is not None and len(others_p)
    op = np.asarray(others_p, float).reshape(-1, 3).tolist() if have else []
    ov = np.asarray(others_v, float).reshape(-1, 3).tolist() if have else []
    sv = None if slot_velocity is None else np.asarray(slot_velocity, float).reshape(3).tolist()
    return follower_command_one(p[0].tolist(), v[0].tolist(), lead_p.tolist(), lead_v.tolist(),
                                float(lead_azimuth), float(lead_pitch),
                                np.asarray(offsets, float).reshape(3).tolist(), world, limits, params,
                                op, ov, lead_turn_rate, sv).to_array()


def _reference_command(forces: ApfForces, p: np.ndarray, v: np.ndarray, lead_p: np.ndarray,
                       lead_v: np.ndarray, v_ff, limits: Limits, params: ApfParams,
                       others_p: np.ndarray | None, others_v: np.ndarray | None) -> ApfCommand:
    """The array path's velocity mapping for one follower whose forces are known."""
    nb_p, nb_v = _neighbours(p, v, lead_p, lead_v, others_p, others_v)
    mask = np.ones((1, len(nb_p)), bool)
    mask[0, 1] = False
    return command_velocity(forces, p, v, v_ff, limits, params, nb_p, nb_v, mask)
