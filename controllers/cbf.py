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
the hard QP's solution. A decision runs, in order: the box-clipped nominal action, which is the
optimum whenever it meets every row (OSQP not called); an exact feasibility presolve
(``hard_feasible``); OSQP with s pinned to 0 (well conditioned) when the rows can be met; and
OSQP with s released when they cannot. A slot whose previous decision needed slack goes to the
relaxed QP first. The hard and the relaxed QP have an OSQP instance each per agent slot, set up
once and warm-started from that slot's previous solve. A slack above ``max_slack`` means
infeasible: the filter returns full braking (steering from the relaxed QP) and sets
``infeasible``. cvxpy solves the same QP in one go as the test reference (``solve_cvxpy``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import osqp
import scipy.sparse as sp

from controllers._cbf_kernels import feasible, scene_rows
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
    act = np.nonzero(scene.active)[0]
    if not len(act):
        return {}
    sim = scene.cfg
    covers = [disc_cover(e) for e in scene.half_extent_m]
    n_disc = np.array([len(c.offsets_m) for c in covers], dtype=np.int64)
    offsets = np.zeros((scene.n, int(n_disc.max())))
    for j, c in enumerate(covers):
        offsets[j, : len(c.offsets_m)] = c.offsets_m
    radius = np.array([c.radius_m for c in covers])
    class_par = np.array(
        [[*accel_map(p), p.accel_min_mps2, p.accel_max_mps2, p.speed_max_mps] for p in (sim.robot, sim.vehicle)]
    )
    par = np.array(
        [
            cfg.gamma1,
            cfg.gamma2,
            cfg.margin_m,
            cfg.range_vehicle_m,
            cfg.range_robot_m,
            0.5 * sim.vehicle.wheelbase_m,
            sim.vehicle.steer_max_rad,
            ROAD_EDGE_Y_M,
            sim.dt_s,
        ]
    )
    f64 = np.float64
    rows, rhs, meta, count, nom, lo, hi = scene_rows(
        act.astype(np.int64),
        np.ascontiguousarray(scene.active, dtype=np.bool_),
        np.ascontiguousarray(scene.is_vehicle, dtype=np.bool_),
        np.ascontiguousarray(scene.pos_m, dtype=f64),
        np.ascontiguousarray(scene.heading_rad, dtype=f64),
        np.ascontiguousarray(scene.route_heading_rad, dtype=f64),
        np.ascontiguousarray(scene.steer_rad, dtype=f64),
        np.ascontiguousarray(scene.speed_mps, dtype=f64),
        np.ascontiguousarray(nominal, dtype=f64),
        offsets,
        n_disc,
        radius,
        class_par,
        par,
        min(cfg.max_neighbours, scene.n),
        cfg.max_rows,
    )
    veh = scene.is_vehicle[act]
    out = {}
    for a, i in enumerate(act):
        m = count[a]
        out[int(i)] = CBFProblem(nom[a], rows[a, :m], rhs[a, :m], meta[a, :m], lo[a], hi[a], bool(veh[a]))
    return out


def hard_feasible(p: CBFProblem, tol: float = 1e-7) -> bool:
    """Whether some u in the box meets every row, A u >= b - tol (an exact presolve).

    The feasible set is a polygon in at most two free action components; it is decided exactly
    (``controllers._cbf_kernels.feasible``: interval intersection, or polygon vertices). This spares
    an infeasible decision OSQP's certificate run (about 150 ADMM iterations).
    """
    if not len(p.b):
        return True
    return bool(feasible(np.ascontiguousarray(p.A, dtype=float), p.b, p.u_lo, p.u_hi, tol))


_OSQP_INFTY = 1e30
"""OSQP's infinity (bounds beyond it are free)."""


@dataclass(frozen=True)
class _Answer:
    """The parts of an OSQP solve the filter reads."""

    x: np.ndarray
    status_val: int
    iter: int
    status_polish: int


@dataclass
class _Solver:
    """One OSQP instance of fixed shape: rows [constraints (max_rows + 6), u_a, u_d, s]."""

    cfg: CBFConfig
    n_con: int
    prob: osqp.OSQP = field(init=False)
    fast: bool = True
    """Call the compiled solver directly (False: through osqp's Python wrapper)."""
    n_solves: int = 0
    n_retries: int = 0
    n_fallbacks: int = 0
    """Solves that OSQP did not converge on and Clarabel answered (``_interior_point``)."""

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
            # (Ruiz scaling stays on: without it the relaxed QP, slack weight 100x the action weights, stalls)
            verbose=False,
        )
        # The compiled solver behind osqp's Python wrapper. Its update() and solve() add about 40 us of
        # Python per call (constant lookups, a namespace of every info field), a third of a
        # decision; both paths give the same iterates (tests/test_cbf.py).
        self._ext = getattr(self.prob, "_solver", None) if self.fast else None

    def _update(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, vals: np.ndarray) -> None:
        if self._ext is None:
            self.prob.update(q=q, l=lower, u=upper, Ax=vals)
            return
        self._ext.update_data_vec(q=q, l=lower, u=upper)
        self._ext.update_data_mat(P_x=None, P_i=None, A_x=vals, A_i=None)

    def _solve(self) -> _Answer:
        if self._ext is None:
            res = self.prob.solve(raise_error=False)
            info = res.info
            x = res.x
        else:
            self._ext.solve()
            info = self._ext.info
            x = self._ext.solution.x
        return _Answer(np.array(x, dtype=float), int(info.status_val), int(info.iter), int(info.status_polish))

    def load(self, p: CBFProblem) -> tuple[np.ndarray, np.ndarray]:
        """The constraint matrix values (CSC order) and lower bounds of ``p``."""
        n, m = self.n_con, len(p.b)
        if m > n:
            raise ValueError(f"CBF problem has {m} rows, the solver was built for {n}")
        # CSC order: column by column, rows ascending; each column ends with its bounds row (1).
        vals = np.zeros((3, n + 1))
        vals[:2, :m] = p.A.T
        vals[2, :m] = 1.0
        vals[:, n] = 1.0
        lower = np.full(n + 3, -_OSQP_INFTY)
        lower[:m] = p.b
        return vals.reshape(-1), lower

    def solve(self, p: CBFProblem, slack_free: bool, slack_value: float = 0.0):
        vals, lower = self.load(p)
        n = self.n_con
        lower[n : n + 2] = p.u_lo
        upper = np.full(n + 3, _OSQP_INFTY)
        upper[n : n + 2] = p.u_hi
        lower[n + 2] = 0.0 if slack_free else slack_value
        upper[n + 2] = _OSQP_INFTY if slack_free else slack_value
        w = ACTION_WEIGHT
        q = np.array([-2 * w[0] * p.nominal[0], -2 * w[1] * p.nominal[1], self.cfg.slack_linear])
        self._update(q, lower, upper, vals)
        self.last = (vals, lower, upper, q)
        res = self._solve()
        self.n_solves += 1
        if res.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED:
            # Slow ADMM convergence (typically from a cold start on the slack phase): go on from
            # where it stopped rather than from scratch.
            res = self._solve()
            self.n_retries += 1
        if not (_status_ok(res) and res.status_polish == 1) and not _status_infeasible(res):
            # Not polished, or out of iterations: once more from a cold start at tighter tolerances.
            first = res
            self.prob.warm_start(x=np.zeros(3), y=np.zeros(self.n_con + 3))
            self.prob.update_settings(eps_abs=1e-8, eps_rel=1e-8, max_iter=50000)
            res = self._solve()
            self.prob.update_settings(eps_abs=self.cfg.eps, eps_rel=self.cfg.eps, max_iter=20000)
            self.n_retries += 1
            if _status_ok(first) and not _status_ok(res):
                res = first  # the tighter retry did not converge: keep the first answer (refined later)
        stalled = not _status_ok(res) and not _status_infeasible(res)
        if stalled:
            # ADMM did not converge even at 1e-8 and 50000 iterations (an ill-conditioned relaxed QP: the
            # slack's weight dwarfs the action's). The same QP through an interior-point method instead.
            res = self._interior_point(vals, lower, upper, q, res.iter)
            self.n_fallbacks += 1
        if stalled or _status_infeasible(res):
            # An infeasibility certificate leaves the ADMM iterate diverged (~1e9), and a stalled one is no
            # better a start; the next solve (the slack phase, or the next decision) must not warm-start from it.
            self.prob.warm_start(x=np.zeros(3), y=np.zeros(self.n_con + 3))
        return res

    def _interior_point(self, vals: np.ndarray, lower: np.ndarray, upper: np.ndarray, q: np.ndarray, iters: int):
        """The QP of the last ``solve`` through Clarabel (an interior-point method, converged to 1e-9), as an
        OSQP-like answer: solved, primal infeasible, or out of iterations. Unpolished, so ``_accept`` runs
        our KKT polish on it."""
        import clarabel

        n = self.n_con
        a = np.zeros((n + 3, 3))
        a[:n] = vals.reshape(3, n + 1)[:, :n].T
        a[n:] = np.eye(3)
        lo, hi = lower >= -_OSQP_INFTY / 2, upper <= _OSQP_INFTY / 2
        eq = lo & hi & (upper - lower <= 1e-12)
        lo, hi = lo & ~eq, hi & ~eq
        # Clarabel: A x + s = b with s in the cones; equalities, then a x <= u, then -a x <= -l.
        rows = np.vstack((a[eq], a[hi], -a[lo]))
        rhs = np.concatenate((upper[eq], upper[hi], -lower[lo]))
        cones = [clarabel.ZeroConeT(int(eq.sum()))] if eq.any() else []
        cones.append(clarabel.NonnegativeConeT(int(hi.sum() + lo.sum())))
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-9
        solver = clarabel.DefaultSolver(
            sp.csc_matrix(np.triu(self.P.toarray())), q, sp.csc_matrix(rows), rhs, cones, settings
        )
        sol = solver.solve()
        status = str(sol.status)
        if status in ("Solved", "AlmostSolved"):
            code = osqp.SolverStatus.OSQP_SOLVED
        elif status in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
            code = osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE
        else:
            code = osqp.SolverStatus.OSQP_MAX_ITER_REACHED
        return _Answer(np.array(sol.x, dtype=float), int(code), iters + int(sol.iterations), 0)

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
    return res.status_val in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


def _status_infeasible(res) -> bool:
    return res.status_val in (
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
        self._solvers: dict[tuple[int, bool], _Solver] = {}
        self._relaxed_last: dict[int, bool] = {}

    def solver(self, slot: int, relaxed: bool = False) -> _Solver:
        """The OSQP instance of agent slot ``slot`` for the hard phase, or (``relaxed``) the slack phase."""
        key = (slot, relaxed)
        if key not in self._solvers:
            self._solvers[key] = _Solver(self.cfg, self.cfg.max_rows + 6)
        return self._solvers[key]

    def prepare(self, slots) -> None:
        """Sets up the OSQP instances of these agent slots now (otherwise at their first QP)."""
        for slot in slots:
            self.solver(int(slot))
            self.solver(int(slot), relaxed=True)

    def solve_problem(self, p: CBFProblem, slot: int = 0, scene: Scene | None = None, i: int = 0) -> CBFResult:
        t0 = time.perf_counter()
        # Exact shortcut: with W = I the box alone is solved by clipping the nominal action; when
        # that point also meets every barrier and road row it is the QP's optimum (slack 0).
        u_box = np.clip(p.nominal, p.u_lo, p.u_hi)
        if not len(p.b) or bool(np.all(p.A @ u_box >= p.b)):
            self._relaxed_last[slot] = False
            return self._result(p, u_box, 0.0, "optimal", 0, t0, scene, i)
        iters = 0
        ok = False
        # Hard phase first (slack pinned at 0, well conditioned), unless this slot needed the slack
        # at its previous decision: consecutive states are alike, so go straight to the relaxed QP.
        # Both give the minimiser of the penalised QP (module doc: the penalty is exact).
        relaxed_first = self._relaxed_last.get(slot, False)
        if not relaxed_first and hard_feasible(p):
            s = self.solver(slot)
            res = s.solve(p, slack_free=False)
            iters = res.iter
            x, ok, _ = self._accept(s, res)
        if ok:
            u, slack, status = x[:2].copy(), 0.0, "optimal"
        else:
            # The relaxed QP on its own instance, warm-started from this slot's previous one.
            s = self.solver(slot, relaxed=True)
            res = s.solve(p, slack_free=True)
            iters += res.iter
            x, ok, exact = self._accept(s, res)
            if ok:
                u, slack = x[:2].copy(), max(float(x[2]), 0.0)
                if not exact:
                    # The slack penalty dominates the objective here, which leaves an unpolished u
                    # loose at ADMM tolerances; with s pinned at its optimum the u-part is well
                    # conditioned again.
                    res3 = s.solve(p, slack_free=False, slack_value=slack + 1e-10)
                    iters += res3.iter
                    x3, ok3, _ = self._accept(s, res3)
                    if ok3:
                        u = x3[:2].copy()
                status = "optimal" if slack == 0.0 else "relaxed" if slack <= self.cfg.max_slack else "infeasible"
            else:
                u, slack, status = p.nominal.copy(), math.inf, "solver_error"
        self._relaxed_last[slot] = slack > 0.0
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
    def _accept(s: _Solver, res) -> tuple[np.ndarray, bool, bool]:
        """(x, usable, exact): usable when solved, or out of iterations but exact after our KKT
        polish; exact when the KKT polish (``_Solver.refine``) verified x as the optimum."""
        if res.x is None or not np.all(np.isfinite(res.x)) or _status_infeasible(res):
            return res.x, False, False
        if _status_ok(res) and res.status_polish == 1:
            return res.x, True, True  # OSQP's own polish: the KKT solution on the active set
        x, exact = s.refine(res.x)
        return x, bool(_status_ok(res) or exact), exact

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
