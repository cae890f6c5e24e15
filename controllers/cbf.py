"""CBF-QP safety filter: the minimal change of an agent's action that keeps barrier constraints.

Which CBF: a **high-order CBF of order 2** (Xiao & Belta, CDC 2019; Ames et al., ECC 2019) on
squared disc-centre distances, because position has relative degree 2 from acceleration. For an
ego disc c and a neighbour disc o with radii summing to D (plus ``margin_m``):

    h = |c - o|^2 - D^2,   h' = 2 (c - o).(c' - o'),   h'' = 2 |c' - o'|^2 + 2 (c - o).(c'' - o'')
    h'' + (g1 + g2) h' + g1 g2 h >= 0                                               (1)

The neighbours follow constant velocity (o'' = 0). The ego's disc acceleration is affine in the
normalised action u = (u_a, u_d) (robots: u_a only):

- robot on its corridor with unit direction e: c'' = a e, a = a_mid + a_half u_a;
- vehicle (kinematic bicycle about the box centre, sim/dynamics.py), with course direction e and
  normal n at the current slip angle, yaw rate r = v sin(beta) / l_r and disc offset o along the
  heading: c'' = a e + (v^2 / l_r) sin(beta(delta)) n - o r^2 e_heading, where sin(beta(delta)) is
  linearised at the nominal steering angle (the one approximation of the filter).

Road edges (vehicles): h = (7 - r) - y_c and h = y_c + (7 - r), with the same order-2 condition.
Speed bounds enter as input bounds, a in [max(a_min, -v / dt), min(a_max, (v_max - v) / dt)], the
accelerations the discrete model can realise within one step.

Each barrier row is scaled to unit norm in action space, so a slack is in normalised action units.
The QP over x = (u_a, u_d, s):

    min (u - u_nom)^T W (u - u_nom) + rho_q s^2 + rho_l s
    s.t. A_i u + s >= b_i (barriers, road),  u_lo <= u <= u_hi,  s >= 0

With rho_l large this is an exact penalty: when the hard constraints can be met, s = 0 and u is
the hard QP's solution. OSQP first solves with s pinned to 0 (well conditioned); only if that is
infeasible does it release s. A slack above ``max_slack`` means infeasible: the filter returns
full braking (steering from the relaxed QP) and sets ``infeasible``. cvxpy solves the same QP in
one go as the test reference (``solve_cvxpy``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import osqp
import scipy.sparse as sp

from controllers.scene import ACTION_WEIGHT, Scene, accel_map, disc_cover
from sim.map import ROAD_EDGE_Y_M


@dataclass(frozen=True)
class CBFConfig:
    """Settings of the CBF-QP filter."""

    gamma1: float = 1.0
    """First class-K gain of the order-2 HOCBF, 1/s."""
    gamma2: float = 2.0
    """Second class-K gain, 1/s."""
    margin_m: float = 0.1
    """Extra clearance added to the sum of disc radii, m."""
    range_vehicle_m: float = 30.0
    """Neighbours of a vehicle within this centre distance get barrier rows, m."""
    range_robot_m: float = 12.0
    max_neighbours: int = 6
    max_rows: int = 40
    """Barrier rows kept per agent (the pairs with the smallest h); the QP has a fixed shape."""
    slack_quadratic: float = 100.0
    slack_linear: float = 1000.0
    """Exact-penalty weight of the slack (larger than any multiplier of the hard problem)."""
    max_slack: float = 0.05
    """A relaxed solution needing more slack than this (normalised units) is infeasible."""
    eps: float = 1e-5
    """OSQP absolute and relative tolerances (solutions are polished; an unpolished one is re-solved at 1e-8)."""

    def __post_init__(self) -> None:
        for name in ("gamma1", "gamma2", "range_vehicle_m", "range_robot_m", "slack_quadratic", "slack_linear"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CBFConfig.{name} must be > 0")
        if self.max_rows < 1 or self.max_neighbours < 1:
            raise ValueError("CBFConfig.max_rows and max_neighbours must be >= 1")
        if self.margin_m < 0 or self.max_slack < 0:
            raise ValueError("CBFConfig.margin_m and max_slack must be >= 0")


@dataclass(frozen=True)
class CBFProblem:
    """The QP for one agent at one step (normalised action units)."""

    nominal: np.ndarray
    """(2,) nominal action."""
    A: np.ndarray
    """(m, 2) unit-norm constraint rows (barriers, then road)."""
    b: np.ndarray
    """(m,) lower bounds: A u + s >= b."""
    row_meta: np.ndarray
    """(m, 3) ints per row: the neighbour's slot (-1: top road edge, -2: bottom), the ego's disc,
    the neighbour's disc (``label(k)`` spells row k out)."""
    u_lo: np.ndarray
    u_hi: np.ndarray
    is_vehicle: bool

    def label(self, k: int) -> str:
        """What row k is, e.g. ``agent 12 disc 0-0`` or ``road top disc 2``."""
        owner, e, o = (int(x) for x in self.row_meta[k])
        if owner >= 0:
            return f"agent {owner} disc {e}-{o}"
        return f"road {'top' if owner == -1 else 'bottom'} disc {e}"


@dataclass(frozen=True)
class CBFResult:
    """What the filter decided for one agent (a record, never a bare action)."""

    action: np.ndarray
    """(2,) executed action, normalised units (the braking fallback when infeasible)."""
    action_phys: np.ndarray
    """(2,) the same in physical units (accel m/s^2, steering rad; robots: accel, 0)."""
    qp_action: np.ndarray
    """(2,) the QP's own solution (equal to ``action`` unless infeasible)."""
    slack: float
    status: str
    """``optimal`` (hard constraints met), ``relaxed`` (slack <= max_slack), ``infeasible``
    (braking fallback) or ``solver_error`` (braking fallback)."""
    infeasible: bool
    active: tuple[str, ...]
    """Labels of the rows that hold with equality (within 1e-6) at the QP solution."""
    solve_ms: float
    iterations: int
    n_rows: int
    build_ms: float = math.nan
    """Time spent building the rows (``filter_scene``: this agent's share of the scene's), ms."""


def _bounds(scene: Scene, i: int) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Input bounds in normalised units (speed bounds folded in) and the accel map a = mid + half u."""
    cfg = scene.cfg
    p = cfg.vehicle if scene.is_vehicle[i] else cfg.robot
    mid, half = accel_map(p)
    v, dt = scene.speed_mps[i], cfg.dt_s
    a_lo = max(p.accel_min_mps2, -v / dt)
    a_hi = min(p.accel_max_mps2, (p.speed_max_mps - v) / dt)
    a_hi = max(a_hi, a_lo)
    lo = np.array([(a_lo - mid) / half, -1.0 if scene.is_vehicle[i] else 0.0])
    hi = np.array([(a_hi - mid) / half, 1.0 if scene.is_vehicle[i] else 0.0])
    return lo, hi, mid, half


def _neighbour_discs(scene: Scene, nb: np.ndarray):
    """Disc centres, velocities (constant velocity) and radii of the neighbours' covers, stacked in
    the order of ``nb``."""
    d = scene.discs
    rank = np.full(scene.n, -1)
    rank[nb] = np.arange(len(nb))
    r = rank[d["owner"]]
    sel = np.nonzero(r >= 0)[0]
    sel = sel[np.argsort(r[sel], kind="stable")]
    return d["centre"][sel], d["velocity"][sel], d["radius"][sel], d["owner"][sel], d["index"][sel]


def build_problem(scene: Scene, i: int, nominal: np.ndarray, cfg: CBFConfig = CBFConfig()) -> CBFProblem:
    """Barrier, road and input constraints of agent ``i`` (module doc, Eq. 1)."""
    g1, g2 = cfg.gamma1, cfg.gamma2
    veh = bool(scene.is_vehicle[i])
    lo, hi, a_mid, a_half = _bounds(scene, i)
    nominal = np.asarray(nominal, dtype=float).copy()
    if not veh:
        nominal[1] = 0.0
    cover = disc_cover(scene.half_extent_m[i])
    v = scene.speed_mps[i]
    if veh:
        l_r = 0.5 * scene.cfg.vehicle.wheelbase_m
        steer_max = scene.cfg.vehicle.steer_max_rad
        beta = math.atan(0.5 * math.tan(scene.steer_rad[i]))
        psi = scene.heading_rad[i]
        e_c = np.array([math.cos(psi + beta), math.sin(psi + beta)])
        n_c = np.array([-e_c[1], e_c[0]])
        e_h = np.array([math.cos(psi), math.sin(psi)])
        n_h = np.array([-e_h[1], e_h[0]])
        yaw = v * math.sin(beta) / l_r
        # sin(beta(delta)) = t / sqrt(1 + t^2) with t = tan(delta) / 2, linearised at the nominal delta.
        d_n = nominal[1] * steer_max
        t = 0.5 * math.tan(d_n)
        g = t / math.sqrt(1 + t * t)
        dg = 0.5 / math.cos(d_n) ** 2 * (1 + t * t) ** -1.5
        lat = v * v / l_r
        # c''(u) = J u + k for each disc: columns d/du_a, d/du_d.
        j_cols = np.stack((a_half * e_c, lat * dg * steer_max * n_c), -1)  # (2, 2)
        k_base = a_mid * e_c + lat * (g - dg * d_n) * n_c
        centres = scene.pos_m[i] + cover.offsets_m[:, None] * e_h  # (n, 2)
        c_vel = v * e_c + cover.offsets_m[:, None] * yaw * n_h  # (n, 2)
        k_disc = k_base - cover.offsets_m[:, None] * yaw**2 * e_h  # (n, 2)
    else:
        hd = scene.route_heading_rad[i]
        e = np.array([math.cos(hd), math.sin(hd)])
        j_cols = np.stack((a_half * e, np.zeros(2)), -1)
        n_d = len(cover.offsets_m)
        centres = scene.pos_m[i] + cover.offsets_m[:, None] * e
        c_vel = np.repeat((v * e)[None], n_d, 0)
        k_disc = np.repeat((a_mid * e)[None], n_d, 0)
    rng = cfg.range_vehicle_m if veh else cfg.range_robot_m
    nb = scene.neighbours(i, rng, cfg.max_neighbours)
    o_c, o_v, o_r, owner, o_k = _neighbour_discs(scene, nb)
    # Every ego disc against every neighbour disc: (n_ego, M) pairs.
    dp = centres[:, None, :] - o_c[None]  # (n, M, 2)
    dv = c_vel[:, None, :] - o_v[None]
    big_d = cover.radius_m + o_r[None] + cfg.margin_m  # (1, M)
    h = (dp * dp).sum(-1) - big_d**2
    h_dot = 2 * (dp * dv).sum(-1)
    row = 2 * dp @ j_cols  # (n, M, 2)
    rhs = -2 * (dv * dv).sum(-1) - 2 * (dp * k_disc[:, None, :]).sum(-1) - (g1 + g2) * h_dot - g1 * g2 * h
    n_e, n_m = h.shape
    a_mat, b_vec, hs = row.reshape(-1, 2), rhs.reshape(-1), h.reshape(-1)
    pair_e = np.repeat(np.arange(n_e), n_m)
    pair_m = np.tile(np.arange(n_m), n_e)
    if len(hs) > cfg.max_rows:
        keep = np.sort(np.argsort(hs, kind="stable")[: cfg.max_rows])
        a_mat, b_vec, pair_e, pair_m = a_mat[keep], b_vec[keep], pair_e[keep], pair_m[keep]
    meta = np.stack((owner[pair_m], pair_e, o_k[pair_m]), -1) if len(pair_m) else np.zeros((0, 3), int)
    if veh:
        # top: h = edge - y, h' = -y', h'' = -y''; bottom: h = y + edge, h' = y', h'' = y''.
        edge = ROAD_EDGE_Y_M - cover.radius_m
        sign = np.repeat(np.array([-1.0, 1.0])[None], len(centres), 0).reshape(-1)  # (2n,)
        y = np.repeat(centres[:, 1], 2)
        yd = np.repeat(c_vel[:, 1], 2)
        ky = np.repeat(k_disc[:, 1], 2)
        road_rows = sign[:, None] * j_cols[1][None]
        road_rhs = -sign * ky - (g1 + g2) * sign * yd - g1 * g2 * (edge + sign * y)
        a_mat = np.concatenate((a_mat, road_rows))
        b_vec = np.concatenate((b_vec, road_rhs))
        road_meta = np.stack((np.where(sign < 0, -1, -2), np.arange(len(sign)) // 2, np.zeros(len(sign), int)), -1)
        meta = np.concatenate((meta, road_meta))
    norm = np.linalg.norm(a_mat, axis=1)
    tiny = norm < 1e-9
    # A row with no action dependence either holds or does not; keep it as a 0 >= b check.
    scale = np.where(tiny, 1.0, norm)
    a_mat, b_vec = a_mat / scale[:, None], b_vec / scale
    return CBFProblem(nominal, a_mat, b_vec, meta.astype(int), lo, hi, veh)


def build_problems(scene: Scene, nominal: np.ndarray, cfg: CBFConfig = CBFConfig()) -> dict[int, CBFProblem]:
    """``build_problem`` for every active agent of ``scene`` at once, vectorised over the agents.

    ``nominal``: (N, 2) normalised actions. Returns {slot: problem}; each problem equals
    ``build_problem(scene, slot, nominal[slot], cfg)`` (same rows in the same order).
    """
    g1, g2 = cfg.gamma1, cfg.gamma2
    act = np.nonzero(scene.active)[0]
    if not len(act):
        return {}
    sim = scene.cfg
    veh = scene.is_vehicle[act]
    nom = np.asarray(nominal, dtype=float)[act].copy()
    nom[~veh, 1] = 0.0
    # Input bounds (as _bounds, per class).
    mid = np.empty(len(act))
    half = np.empty(len(act))
    a_min, a_max, v_max = (np.empty(len(act)) for _ in range(3))
    for flag, par in ((True, sim.vehicle), (False, sim.robot)):
        m = veh == flag
        mid[m], half[m] = accel_map(par)
        a_min[m], a_max[m], v_max[m] = par.accel_min_mps2, par.accel_max_mps2, par.speed_max_mps
    v = scene.speed_mps[act]
    a_lo = np.maximum(a_min, -v / sim.dt_s)
    a_hi = np.maximum(np.minimum(a_max, (v_max - v) / sim.dt_s), a_lo)
    lo = np.stack(((a_lo - mid) / half, np.where(veh, -1.0, 0.0)), -1)
    hi = np.stack(((a_hi - mid) / half, np.where(veh, 1.0, 0.0)), -1)
    # Ego disc covers, padded to the largest disc count; radius per agent.
    covers = [disc_cover(scene.half_extent_m[i]) for i in act]
    n_disc = np.array([len(c.offsets_m) for c in covers])
    dm = int(n_disc.max())
    off = np.zeros((len(act), dm))
    for k, c in enumerate(covers):
        off[k, : len(c.offsets_m)] = c.offsets_m
    ego_ok = np.arange(dm)[None] < n_disc[:, None]  # (A, Dm)
    rad = np.array([c.radius_m for c in covers])
    # Ego kinematics: c'' = J u + k per disc (see build_problem).
    l_r = 0.5 * sim.vehicle.wheelbase_m
    steer_max = sim.vehicle.steer_max_rad
    beta = np.where(veh, np.arctan(0.5 * np.tan(scene.steer_rad[act])), 0.0)
    psi = np.where(veh, scene.heading_rad[act], scene.route_heading_rad[act])
    e_c = np.stack((np.cos(psi + beta), np.sin(psi + beta)), -1)
    n_c = np.stack((-e_c[:, 1], e_c[:, 0]), -1)
    e_h = np.stack((np.cos(psi), np.sin(psi)), -1)
    n_h = np.stack((-e_h[:, 1], e_h[:, 0]), -1)
    yaw = np.where(veh, v * np.sin(beta) / l_r, 0.0)
    d_n = nom[:, 1] * steer_max
    t = 0.5 * np.tan(d_n)
    gg = t / np.sqrt(1 + t * t)
    dg = 0.5 / np.cos(d_n) ** 2 * (1 + t * t) ** -1.5
    lat = np.where(veh, v * v / l_r, 0.0)
    steer_col = np.where(veh[:, None], (lat * dg * steer_max)[:, None] * n_c, 0.0)
    j_cols = np.stack((half[:, None] * e_c, steer_col), -1)  # (A, 2, 2)
    k_base = mid[:, None] * e_c + np.where(veh[:, None], (lat * (gg - dg * d_n))[:, None] * n_c, 0.0)
    centres = scene.pos_m[act][:, None, :] + off[..., None] * e_h[:, None, :]  # (A, Dm, 2)
    c_vel = v[:, None, None] * e_c[:, None, :] + (off * yaw[:, None])[..., None] * n_h[:, None, :]
    k_disc = k_base[:, None, :] - (off * yaw[:, None] ** 2)[..., None] * e_h[:, None, :]
    # Neighbours: up to max_neighbours other active agents within range, nearest first (stable).
    rng = np.where(veh, cfg.range_vehicle_m, cfg.range_robot_m)
    dist = np.hypot(*(scene.pos_m[None, :, :] - scene.pos_m[act][:, None, :]).transpose(2, 0, 1))  # (A, N)
    ok = scene.active[None, :] & (dist < rng[:, None])
    ok[np.arange(len(act)), act] = False
    kmax = min(cfg.max_neighbours, scene.n)
    order = np.argsort(np.where(ok, dist, np.inf), axis=1, kind="stable")[:, :kmax]  # (A, K)
    nb_ok = np.take_along_axis(ok, order, 1)
    # Neighbour discs (A, K, Dm) from the scene's disc table, owner-major like _neighbour_discs.
    d = scene.discs
    first = np.searchsorted(d["owner"], np.arange(scene.n))
    count = np.bincount(d["owner"], minlength=scene.n)
    slot_k = np.arange(dm)[None, None]
    o_ok = nb_ok[..., None] & (slot_k < count[order][..., None])
    o_ix = np.where(o_ok, first[order][..., None] + slot_k, 0)
    o_c, o_v, o_r = d["centre"][o_ix], d["velocity"][o_ix], d["radius"][o_ix]  # (A, K, Dm, ...)
    # Pairs (A, Dm_ego, K * Dm): the same order as build_problem's (ego disc major).
    o_c, o_v, o_r = o_c.reshape(len(act), -1, 2), o_v.reshape(len(act), -1, 2), o_r.reshape(len(act), -1)
    pair_ok = ego_ok[:, :, None] & o_ok.reshape(len(act), 1, -1)
    dp = centres[:, :, None, :] - o_c[:, None]
    dv = c_vel[:, :, None, :] - o_v[:, None]
    big_d = rad[:, None, None] + o_r[:, None, :] + cfg.margin_m
    h = (dp * dp).sum(-1) - big_d**2
    h_dot = 2 * (dp * dv).sum(-1)
    rows = 2 * np.einsum("aemi,aij->aemj", dp, j_cols)
    rhs = -2 * (dv * dv).sum(-1) - 2 * (dp * k_disc[:, :, None, :]).sum(-1) - (g1 + g2) * h_dot - g1 * g2 * h
    n_pairs = rows.shape[1] * rows.shape[2]
    flat_ok = pair_ok.reshape(len(act), n_pairs)
    flat_h = np.where(flat_ok, h.reshape(len(act), n_pairs), np.inf)
    rank = np.argsort(flat_h, axis=1, kind="stable")
    keep_flags = np.zeros_like(flat_ok)
    np.put_along_axis(keep_flags, rank[:, : cfg.max_rows], True, 1)
    keep_flags &= flat_ok
    rows = rows.reshape(len(act), n_pairs, 2)
    rhs = rhs.reshape(len(act), n_pairs)
    pe = np.repeat(np.arange(dm), n_pairs // dm)
    pm = np.tile(np.arange(n_pairs // dm), dm)
    meta = np.stack(
        (
            np.repeat(order, dm, axis=1)[:, pm],
            np.broadcast_to(pe, rows.shape[:2]),
            np.tile(np.arange(dm), kmax)[pm][None].repeat(len(act), 0),
        ),
        -1,
    )  # (A, P, 3)
    # Road rows (vehicles): per ego disc, top then bottom (build_problem's order).
    sign = np.tile(np.array([-1.0, 1.0]), dm)  # (2 Dm,)
    edge = (ROAD_EDGE_Y_M - rad)[:, None]
    y, yd, ky = (np.repeat(x[..., 1], 2, axis=1) for x in (centres, c_vel, k_disc))  # (A, 2 Dm)
    road_rows = sign[None, :, None] * j_cols[:, 1][:, None, :]
    road_rhs = -sign * ky - (g1 + g2) * sign * yd - g1 * g2 * (edge + sign * y)
    road_ok = veh[:, None] & np.repeat(ego_ok, 2, axis=1)
    road_meta = np.stack(
        np.broadcast_arrays(np.where(sign < 0, -1, -2)[None], (np.arange(2 * dm) // 2)[None], np.zeros((1, 1), int)), -1
    )
    all_rows = np.concatenate((rows, road_rows), 1)
    all_rhs = np.concatenate((rhs, road_rhs), 1)
    all_ok = np.concatenate((keep_flags, road_ok), 1)
    all_meta = np.concatenate((meta, np.broadcast_to(road_meta, (len(act), 2 * dm, 3))), 1).astype(int)
    norm = np.sqrt((all_rows * all_rows).sum(-1))
    scale = np.where(norm < 1e-9, 1.0, norm)
    all_rows = all_rows / scale[..., None]
    all_rhs = all_rhs / scale
    out = {}
    for a, i in enumerate(act):
        sel = all_ok[a]
        out[int(i)] = CBFProblem(
            nom[a], all_rows[a, sel], all_rhs[a, sel], all_meta[a, sel], lo[a], hi[a], bool(veh[a])
        )
    return out


@dataclass
class _Solver:
    """One OSQP instance of fixed shape: rows [constraints (max_rows + 6), u_a, u_d, s]."""

    cfg: CBFConfig
    n_con: int
    prob: osqp.OSQP = field(init=False)
    n_solves: int = 0
    n_retries: int = 0

    def __post_init__(self):
        w = ACTION_WEIGHT
        self.P = sp.csc_matrix(np.diag([2 * w[0], 2 * w[1], 2 * self.cfg.slack_quadratic]))
        n = self.n_con
        dense = np.ones((n + 3, 3))
        dense[n:, :] = np.eye(3)
        self.pattern = sp.csc_matrix(dense)  # all constraint entries stored, bounds rows identity
        if self.pattern.nnz != 3 * (n + 1):
            raise AssertionError("unexpected sparsity pattern")
        self.prob = osqp.OSQP()
        self.prob.setup(
            P=self.P,
            q=np.zeros(3),
            A=self.pattern,
            l=-np.inf * np.ones(n + 3),
            u=np.inf * np.ones(n + 3),
            eps_abs=self.cfg.eps,
            eps_rel=self.cfg.eps,
            max_iter=20000,
            polishing=True,
            warm_starting=True,
            adaptive_rho_interval=25,  # a fixed interval: OSQP's default is timing-based, hence not reproducible
            verbose=False,
        )

    def load(self, p: CBFProblem) -> np.ndarray:
        n, m = self.n_con, len(p.b)
        if m > n:
            raise ValueError(f"CBF problem has {m} rows, the solver was built for {n}")
        ax = np.zeros((n, 3))
        ax[:m, :2] = p.A
        ax[:m, 2] = 1.0
        # CSC order: column by column, rows ascending (the bounds rows hold the identity).
        vals = np.concatenate([np.append(ax[:, c], 1.0) for c in range(3)])
        lower = np.full(n + 3, -np.inf)
        lower[:m] = p.b
        return vals, lower

    def solve(self, p: CBFProblem, slack_free: bool, slack_value: float = 0.0):
        vals, lower = self.load(p)
        n = self.n_con
        lower[n : n + 2] = p.u_lo
        upper = np.full(n + 3, np.inf)
        upper[n : n + 2] = p.u_hi
        lower[n + 2] = 0.0 if slack_free else slack_value
        upper[n + 2] = np.inf if slack_free else slack_value
        w = ACTION_WEIGHT
        q = np.array([-2 * w[0] * p.nominal[0], -2 * w[1] * p.nominal[1], self.cfg.slack_linear])
        self.prob.update(q=q, l=lower, u=upper, Ax=vals)
        self.last = (vals, lower, upper, q)
        res = self.prob.solve(raise_error=False)
        self.n_solves += 1
        if res.info.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED:
            # Slow ADMM convergence (typically from a cold start on the slack phase): go on from
            # where it stopped rather than from scratch.
            res = self.prob.solve(raise_error=False)
            self.n_retries += 1
        if not (_status_ok(res) and res.info.status_polish == 1) and not _status_infeasible(res):
            # Not polished, or out of iterations: once more from a cold start at tighter tolerances.
            first = res
            self.prob.warm_start(x=np.zeros(3), y=np.zeros(self.n_con + 3))
            self.prob.update_settings(eps_abs=1e-8, eps_rel=1e-8, max_iter=50000)
            res = self.prob.solve(raise_error=False)
            self.prob.update_settings(eps_abs=self.cfg.eps, eps_rel=self.cfg.eps, max_iter=20000)
            self.n_retries += 1
            if _status_ok(first) and not _status_ok(res):
                res = first  # the tighter retry did not converge: keep the first answer (refined later)
        if _status_infeasible(res):
            # An infeasibility certificate leaves the ADMM iterate diverged (~1e9); the next solve
            # (the slack phase, or the next decision) must not warm-start from it.
            self.prob.warm_start(x=np.zeros(3), y=np.zeros(self.n_con + 3))
        return res

    def refine(self, x: np.ndarray) -> tuple[np.ndarray, bool]:
        """Exact solution on the active set guessed from an ADMM iterate ``x`` (our own polish).

        Solves the KKT system of the rows that are tight at ``x`` and keeps the result only if it is
        feasible, stationary and its multipliers have the right signs (then it is the optimum, and
        the flag is True); otherwise returns ``x`` unchanged and False.
        """
        vals, lower, upper, q = self.last
        n = self.n_con
        a = np.zeros((n + 3, 3))
        a[:n] = vals.reshape(3, n + 1)[:, :n].T
        a[n:] = np.eye(3)
        ax = a @ x
        p = self.P.toarray()
        for rel in (1e-6, 1e-5, 1e-4, 1e-3):  # guesses of the active set, tightest first
            tol = rel * (1.0 + np.abs(ax))
            at_lo = np.isfinite(lower) & (ax - lower <= tol)
            at_hi = np.isfinite(upper) & (upper - ax <= tol) & ~at_lo
            act = np.nonzero(at_lo | at_hi)[0]
            # The guess itself, then (degenerate vertices) the guess less one row.
            for drop in [None, *range(len(act))] if len(act) <= 8 else [None]:
                sub = act if drop is None else np.delete(act, drop)
                xr = self._kkt(p, q, a, lower, upper, sub, at_lo, at_hi)
                if xr is not None:
                    return xr, True
        return x, False

    @staticmethod
    def _kkt(p, q, a, lower, upper, act, at_lo, at_hi):
        """The equality-constrained QP on rows ``act``, if its solution is the optimum (else None)."""
        rhs = np.where(at_lo, lower, upper)[act]
        k = len(act)
        kkt = np.zeros((3 + k, 3 + k))
        kkt[:3, :3] = p
        kkt[:3, 3:] = a[act].T
        kkt[3:, :3] = a[act]
        sol, *_ = np.linalg.lstsq(kkt, np.concatenate((-q, rhs)), rcond=1e-12)
        xr, lam = sol[:3], sol[3:]
        ar = a @ xr
        feasible = np.all(ar >= lower - 1e-9) and np.all(ar <= upper + 1e-9)
        # Stationarity P x + q + A^T lam = 0: a lower-active row needs lam <= 0, an upper-active
        # one lam >= 0 (rows with equal bounds may take either sign).
        eq = (upper - lower)[act] <= 1e-12
        signs_ok = np.all(eq | (at_lo[act] & (lam <= 1e-9)) | (at_hi[act] & (lam >= -1e-9)))
        stationary = np.abs(p @ xr + q + a[act].T @ lam).max() <= 1e-8
        return xr if feasible and signs_ok and stationary else None


def _status_ok(res) -> bool:
    return res.info.status_val in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


def _status_infeasible(res) -> bool:
    return res.info.status_val in (
        osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
        osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
    )


class CBFFilter:
    """The CBF-QP filter with its OSQP instances set up once and updated every decision.

    One instance per agent slot (so each warm-starts from its own previous solution); call
    ``filter(scene, i, nominal)`` for agent i.
    """

    def __init__(self, cfg: CBFConfig = CBFConfig()):
        self.cfg = cfg
        self._solvers: dict[int, _Solver] = {}

    def solver(self, slot: int) -> _Solver:
        if slot not in self._solvers:
            self._solvers[slot] = _Solver(self.cfg, self.cfg.max_rows + 6)
        return self._solvers[slot]

    def solve_problem(self, p: CBFProblem, slot: int = 0, scene: Scene | None = None, i: int = 0) -> CBFResult:
        t0 = time.perf_counter()
        # Exact shortcut: with W = I the box alone is solved by clipping the nominal action; when
        # that point also meets every barrier and road row it is the QP's optimum (slack 0).
        u_box = np.clip(p.nominal, p.u_lo, p.u_hi)
        if not len(p.b) or bool(np.all(p.A @ u_box >= p.b)):
            return self._result(p, u_box, 0.0, "optimal", 0, t0, scene, i)
        s = self.solver(slot)
        res = s.solve(p, slack_free=False)
        iters = res.info.iter
        x, ok = self._accept(s, res)
        if ok:
            u, slack, status = x[:2].copy(), 0.0, "optimal"
        else:
            res = s.solve(p, slack_free=True)
            iters += res.info.iter
            x, ok = self._accept(s, res)
            if ok:
                u, slack = x[:2].copy(), max(float(x[2]), 0.0)
                # The slack penalty dominates the objective here, which leaves u loose at ADMM
                # tolerances; with s pinned at its optimum the u-part is well conditioned again.
                res3 = s.solve(p, slack_free=False, slack_value=slack + 1e-10)
                iters += res3.info.iter
                x3, ok3 = self._accept(s, res3)
                if ok3:
                    u = x3[:2].copy()
                status = "relaxed" if slack <= self.cfg.max_slack else "infeasible"
            else:
                u, slack, status = p.nominal.copy(), math.inf, "solver_error"
        return self._result(p, u, slack, status, iters, t0, scene, i)

    def _result(self, p: CBFProblem, u, slack: float, status: str, iters: int, t0: float, scene, i: int) -> CBFResult:
        u = np.clip(u, p.u_lo, p.u_hi)
        solve_ms = 1e3 * (time.perf_counter() - t0)
        action = u.copy()
        infeasible = status in ("infeasible", "solver_error")
        if infeasible:
            action = np.array([p.u_lo[0], u[1]])  # full braking the model can realise, QP's steering
        resid = p.A @ u + min(slack, 1e9) - p.b if len(p.b) else np.zeros(0)
        active = tuple(p.label(k) for k in np.nonzero(np.abs(resid) <= 1e-6)[0])
        return CBFResult(
            action=action,
            action_phys=_to_phys(action, p, scene, i),
            qp_action=u,
            slack=slack,
            status=status,
            infeasible=infeasible,
            active=active,
            solve_ms=solve_ms,
            iterations=int(iters),
            n_rows=len(p.b),
        )

    @staticmethod
    def _accept(s: _Solver, res) -> tuple[np.ndarray, bool]:
        """An OSQP answer we can use: solved, or out of iterations but exact after our KKT polish."""
        if res.x is None or not np.all(np.isfinite(res.x)) or _status_infeasible(res):
            return res.x, False
        x, exact = s.refine(res.x)
        return x, bool(_status_ok(res) or exact)

    def filter(self, scene: Scene, i: int, nominal: np.ndarray) -> CBFResult:
        """The filtered action of agent ``i`` of ``scene`` for a nominal action in normalised units."""
        return self.solve_problem(build_problem(scene, i, nominal, self.cfg), slot=i, scene=scene, i=i)

    def filter_scene(self, scene: Scene, nominal: np.ndarray) -> dict[int, CBFResult]:
        """Every active agent of ``scene`` at once: {slot: result} for (N, 2) nominal actions.

        The same decisions as ``filter`` per agent; the rows are built vectorised over the scene
        (``build_problems``), and each result's ``build_ms`` is its share of that time."""
        t0 = time.perf_counter()
        problems = build_problems(scene, nominal, self.cfg)
        share = 1e3 * (time.perf_counter() - t0) / max(len(problems), 1)
        out = {}
        for i, p in problems.items():
            r = self.solve_problem(p, slot=i, scene=scene, i=i)
            out[i] = replace(r, build_ms=share)
        return out


def _to_phys(u: np.ndarray, p: CBFProblem, scene: Scene | None, i: int) -> np.ndarray:
    if scene is None:
        return np.full(2, np.nan)
    par = scene.cfg.vehicle if p.is_vehicle else scene.cfg.robot
    mid, half = accel_map(par)
    steer = u[1] * scene.cfg.vehicle.steer_max_rad if p.is_vehicle else 0.0
    return np.array([mid + half * u[0], steer])


_REFERENCE_SETTINGS = {
    "HIGHS": {"verbose": False},
    "CLARABEL": {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "max_iter": 500},
}


def solve_cvxpy(p: CBFProblem, cfg: CBFConfig = CBFConfig(), solver: str = "HIGHS") -> tuple[np.ndarray, float, str]:
    """The same QP through cvxpy in one go (slack free from the start): (u, slack, status).

    HiGHS is the default solver and Clarabel (interior point) the fallback. With the slack active
    the u-part is re-solved with s fixed at its optimum (same minimiser, see the comment below)."""
    import cvxpy as cp

    # Components with equal bounds (a robot's unused steering) are constants, not variables: an
    # interior-point method handles a zero-width box badly.
    free = p.u_hi > p.u_lo
    u_free = cp.Variable(int(free.sum()))
    fixed = np.where(free, 0.0, p.u_lo)
    sel = np.eye(2)[:, free]  # (2, n_free)
    u = sel @ u_free + fixed
    s = cp.Variable(nonneg=True)
    w = ACTION_WEIGHT
    obj = cp.sum(cp.multiply(w, cp.square(u - p.nominal))) + cfg.slack_quadratic * cp.square(s) + cfg.slack_linear * s
    cons = [u_free >= p.u_lo[free], u_free <= p.u_hi[free]]
    if len(p.b):
        cons.append(p.A @ u + s >= p.b)
    status = _solve_reference(cp.Problem(cp.Minimize(obj), cons), solver)
    if u_free.value is None:
        return np.full(2, np.nan), math.nan, status
    s_opt = max(float(s.value), 0.0)
    if s_opt > 0.0 and len(p.b):
        # When the slack is active its penalty dominates the objective, and a solver's relative
        # tolerance then leaves u loose (by about 1e-4). The objective separates in u and s, so with
        # s held at its optimum the u-part alone (well scaled) has the same unique minimiser.
        stage2 = [u_free >= p.u_lo[free], u_free <= p.u_hi[free], p.A @ u + s_opt + 1e-10 >= p.b]
        _solve_reference(cp.Problem(cp.Minimize(cp.sum(cp.multiply(w, cp.square(u - p.nominal)))), stage2), solver)
    if u_free.value is None:
        return np.full(2, np.nan), math.nan, status
    return sel @ np.asarray(u_free.value, dtype=float) + fixed, s_opt, status


def _solve_reference(prob, solver: str) -> str:
    import cvxpy as cp

    status = "not solved"
    for name in dict.fromkeys((solver, "CLARABEL")):
        try:
            prob.solve(solver=name, **_REFERENCE_SETTINGS.get(name, {}))
            status = prob.status
        except cp.error.SolverError:
            continue
        if status in ("optimal", "optimal_inaccurate") and all(v.value is not None for v in prob.variables()):
            break
    return status
