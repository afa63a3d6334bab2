"""An independent NumPy/scipy implementation of the Table 2 tracking run (docs/model.md 1-6).

Written from docs/model.md directly (it imports nothing from ``mole_jax``), as the baseline the
benchmarks compare against: the same equations, integrated by ``scipy.integrate.solve_ivp``
(BDF, LSODA, Radau) or by a plain NumPy fixed-step loop.

The case: constant soil (``k1``, ``k2``), ``paper`` projection, ``incremental`` memory,
PD tracking with ``independent`` actuation (Eq. 24), a dogleg plan (docs/model.md section 6).
The state is the 11 components integrated by mole_jax, in the same order:
``(x, y, theta, vx, vy, omega, Nx, Ny, Ntheta, work, dissipation)`` (m, m, rad, m/s, m/s,
rad/s, N, N, N m, J, J), so that both sides integrate the same system.

Equations (global frame; ``T`` the rotation of Eq. 3, ``v_b = T^T rdot``):

    m rddot         = T [P - N_x - C_x v_bx,  F - N_y - C_y v_by]
    J_0 thetaddot   = M - N_theta - C_theta thetadot
    dN/dt           = ((k1e + k_f) v_bx,  k2e v_by,  G_re thetadot)
    (P, F, M)       = K_P e + K_D edot,   e = (T^T (r_d - r), theta_d - theta)
    k1e = k1 cos - k2 sin,  k2e = k2 cos + k1 sin,  G_re = (a^3 + b^3)/(3 L_B) k2e
    k_f = mu rho g pi R L_B,  J_0 = m (a^3 + b^3) / (3 L_B)
    d work/dt = P v_bx + F v_by + M thetadot
    d dissipation/dt = C_x v_bx^2 + C_y v_by^2 + C_theta thetadot^2

`jacobian` is the analytic Jacobian ``df/dz`` (checked against finite differences in
`check_jacobian`), passed to the implicit scipy methods.
"""

import dataclasses
import math
import time

import numpy as np
import scipy.integrate

N_STATE = 11


@dataclasses.dataclass(frozen=True)
class Params:
    """The Table 2 case's parameters (SI), defaults as docs/model.md and Table 1/2."""

    mass: float = 1.0  # kg
    length: float = 1.0  # m, L_B
    diameter: float = 0.08  # m, 2R
    a_over_b: float = 0.25
    k1: float = 10.0  # N/m
    k2: float = 5.0  # N/m
    mu: float = 0.1
    density: float = 1500.0  # kg/m^3
    gravity: float = 1.62  # m/s^2, the Moon
    cx: float = 10.0  # kg/s
    cy: float = 10.0  # kg/s
    ctheta: float = 100.0  # kg m^2/s
    kp: tuple = (1e3, 8e3, 1e4)
    kd: tuple = (100.0, 100.0, 1e4)
    kickoff: float = 2.0  # m
    radius: float = 100.0  # m, R_s
    angle_deg: float = 3.0  # deg, theta_R
    total_depth: float = 10.0  # m
    speed: float = 0.002  # m/s, V_s

    @property
    def lever(self) -> float:
        """``(a^3 + b^3) / (3 L_B)``, m^2."""
        b = self.length / (1.0 + self.a_over_b)
        a = self.length - b
        return (a**3 + b**3) / (3.0 * self.length)

    @property
    def inertia(self) -> float:
        """``J_0``, kg m^2 (Eq. 6)."""
        return self.mass * self.lever

    @property
    def kf(self) -> float:
        """``k_f = mu rho g pi R L_B``, N/m (Eq. 9)."""
        return self.mu * self.density * self.gravity * math.pi * self.diameter / 2 * self.length


class Dogleg:
    """Vertical hold, arc of radius ``R_s`` turning by ``theta_R``, tangent hold (Fig. 13).

    ``s(t) = V_s t`` held at the end; ``q_d = (x_p, y_p, theta_p)``,
    ``qdot_d = V_s (cos theta_p, sin theta_p, kappa)``; the segment at time ``t`` is the
    last one whose start time ``<= t``.
    """

    def __init__(self, p: Params):
        th_r = math.radians(p.angle_deg)
        arc_depth = p.radius * math.sin(abs(th_r))
        tangent = max((p.total_depth - p.kickoff - arc_depth) / math.cos(th_r), 0.0)
        self.lengths = np.array([p.kickoff, p.radius * abs(th_r), tangent])
        self.kappas = np.array([0.0, math.copysign(1.0, th_r) / p.radius, 0.0])
        self.speed = p.speed
        self.length = float(self.lengths.sum())
        self.duration = self.length / p.speed
        ends = np.cumsum(self.lengths)
        self.start_times = np.concatenate([[0.0], ends[:-1] / p.speed])
        # Start point and heading of each segment.
        starts = [(0.0, 0.0, 0.0)]
        for length, kappa in zip(self.lengths[:-1], self.kappas[:-1], strict=True):
            starts.append(_advance(*starts[-1], kappa, length))
        self.starts = np.array(starts)

    @property
    def jump_times(self) -> np.ndarray:
        """Segment changes and the plan's end, s (where ``qdot_d`` jumps)."""
        return np.concatenate([self.start_times[1:], [self.duration]])

    def state(self, t: float):
        """``(x_d, y_d, theta_d), (vx_d, vy_d, omega_d)`` at time ``t``, s."""
        i = int(np.searchsorted(self.start_times, t, side="right")) - 1
        i = min(max(i, 0), len(self.lengths) - 1)
        local = min(max(self.speed * (t - self.start_times[i]), 0.0), self.lengths[i])
        kappa = self.kappas[i]
        x, y, th = _advance(*self.starts[i], kappa, local)
        v = self.speed if 0.0 <= t < self.duration else 0.0
        return (x, y, th), (v * math.cos(th), v * math.sin(th), v * kappa)


def _advance(x, y, th, kappa, s):
    """Exact motion ``s`` along an arc of curvature ``kappa`` (straight when 0)."""
    if abs(kappa) < 1e-12:
        return x + s * math.cos(th), y + s * math.sin(th), th
    th1 = th + kappa * s
    return (
        x + (math.sin(th1) - math.sin(th)) / kappa,
        y - (math.cos(th1) - math.cos(th)) / kappa,
        th1,
    )


class Table2:
    """The right-hand side ``f(t, z)`` and its Jacobian for `Params` (plain NumPy)."""

    def __init__(self, p: Params = Params()):
        self.p = p
        self.plan = Dogleg(p)
        self.kp = np.asarray(p.kp, float)
        self.kd = np.asarray(p.kd, float)
        self.lever = p.lever
        self.inertia = p.inertia
        self.kf = p.kf
        self.nfev = 0
        self.njev = 0

    def _parts(self, t, z):
        p = self.p
        x, y, th, vx, vy, om, nx, ny, nth = z[:9]
        c, s = math.cos(th), math.sin(th)
        (xd, yd, thd), (vxd, vyd, omd) = self.plan.state(t)
        vbx, vby = c * vx + s * vy, -s * vx + c * vy
        dx, dy, dvx, dvy = xd - x, yd - y, vxd - vx, vyd - vy
        ex, ey = c * dx + s * dy, -s * dx + c * dy
        evx, evy = c * dvx + s * dvy, -s * dvx + c * dvy
        kp, kd = self.kp, self.kd
        P = kp[0] * ex + kd[0] * evx
        F = kp[1] * ey + kd[1] * evy
        M = kp[2] * (thd - th) + kd[2] * (omd - om)
        fbx = P - nx - p.cx * vbx
        fby = F - ny - p.cy * vby
        k1e = p.k1 * c - p.k2 * s
        k2e = p.k2 * c + p.k1 * s
        return locals()

    def __call__(self, t, z):
        """``dz/dt``."""
        self.nfev += 1
        q = self._parts(t, z)
        p, c, s = self.p, q["c"], q["s"]
        fbx, fby, vbx, vby, om = q["fbx"], q["fby"], q["vbx"], q["vby"], q["om"]
        k1e, k2e = q["k1e"], q["k2e"]
        out = np.empty(N_STATE)
        out[0], out[1], out[2] = q["vx"], q["vy"], om
        out[3] = (c * fbx - s * fby) / p.mass
        out[4] = (s * fbx + c * fby) / p.mass
        out[5] = (q["M"] - q["nth"] - p.ctheta * om) / self.inertia
        out[6] = (k1e + self.kf) * vbx
        out[7] = k2e * vby
        out[8] = self.lever * k2e * om
        out[9] = q["P"] * vbx + q["F"] * vby + q["M"] * om
        out[10] = p.cx * vbx**2 + p.cy * vby**2 + p.ctheta * om**2
        return out

    def jacobian(self, t, z):
        """Analytic ``df/dz``, shape (11, 11)."""
        self.njev += 1
        q = self._parts(t, z)
        p, c, s = self.p, q["c"], q["s"]
        kp, kd = self.kp, self.kd
        vbx, vby, ex, ey, evx, evy = q["vbx"], q["vby"], q["ex"], q["ey"], q["evx"], q["evy"]
        fbx, fby, k1e, k2e, om = q["fbx"], q["fby"], q["k1e"], q["k2e"], q["om"]
        P, F, M = q["P"], q["F"], q["M"]
        X, Y, TH, VX, VY, OM, NX, NY, NTH = range(9)
        # Gradients (over the 11 states) of the body-axis quantities.
        g = lambda: np.zeros(N_STATE)  # noqa: E731
        d_vbx, d_vby = g(), g()
        d_vbx[[TH, VX, VY]] = vby, c, s
        d_vby[[TH, VX, VY]] = -vbx, -s, c
        d_ex, d_ey, d_evx, d_evy = g(), g(), g(), g()
        d_ex[[X, Y, TH]] = -c, -s, ey
        d_ey[[X, Y, TH]] = s, -c, -ex
        d_evx[[VX, VY, TH]] = -c, -s, evy
        d_evy[[VX, VY, TH]] = s, -c, -evx
        d_P = kp[0] * d_ex + kd[0] * d_evx
        d_F = kp[1] * d_ey + kd[1] * d_evy
        d_M = g()
        d_M[[TH, OM]] = -kp[2], -kd[2]
        d_fbx = d_P - p.cx * d_vbx
        d_fbx[NX] -= 1.0
        d_fby = d_F - p.cy * d_vby
        d_fby[NY] -= 1.0
        d_k1e, d_k2e = g(), g()
        d_k1e[TH], d_k2e[TH] = -k2e, k1e
        jac = np.zeros((N_STATE, N_STATE))
        jac[0, VX] = jac[1, VY] = jac[2, OM] = 1.0
        jac[3] = (c * d_fbx - s * d_fby) / p.mass
        jac[3, TH] += (-s * fbx - c * fby) / p.mass
        jac[4] = (s * d_fbx + c * d_fby) / p.mass
        jac[4, TH] += (c * fbx - s * fby) / p.mass
        jac[5] = d_M / self.inertia
        jac[5, NTH] -= 1.0 / self.inertia
        jac[5, OM] -= p.ctheta / self.inertia
        jac[6] = (k1e + self.kf) * d_vbx + vbx * d_k1e
        jac[7] = k2e * d_vby + vby * d_k2e
        jac[8] = self.lever * om * d_k2e
        jac[8, OM] += self.lever * k2e
        jac[9] = P * d_vbx + vbx * d_P + F * d_vby + vby * d_F + om * d_M
        jac[9, OM] += M
        jac[10] = 2 * (p.cx * vbx * d_vbx + p.cy * vby * d_vby)
        jac[10, OM] += 2 * p.ctheta * om
        return jac


def check_jacobian(model: Table2, t: float, z: np.ndarray, eps: float = 1e-7) -> float:
    """Largest relative difference between `jacobian` and central differences."""
    jac = model.jacobian(t, z)
    fd = np.zeros_like(jac)
    for j in range(N_STATE):
        h = eps * max(1.0, abs(z[j]))
        zp, zm = z.copy(), z.copy()
        zp[j] += h
        zm[j] -= h
        fd[:, j] = (model(t, zp) - model(t, zm)) / (2 * h)
    return float(np.max(np.abs(jac - fd)) / max(np.max(np.abs(fd)), 1e-300))


def _times(model: Table2, t_eval, t_end) -> tuple[np.ndarray, float]:
    """Save times (default 121 over the run) and the end of the run (default: the plan's
    end, or the last save time if that is later)."""
    t1 = model.plan.duration if t_end is None else float(t_end)
    if t_eval is None:
        t_eval = np.linspace(0.0, t1, 121)
    t_eval = np.asarray(t_eval, float)
    return t_eval, max(t1, float(t_eval[-1]))


def solve_ivp(
    p: Params = Params(),
    t_eval: np.ndarray | None = None,
    *,
    method: str = "BDF",
    rtol: float = 1e-6,
    atol: float = 1e-9,
    jacobian: bool = True,
    restart_at_jumps: bool = True,
    t_end: float | None = None,
) -> dict:
    """Integrate the Table 2 run with ``scipy.integrate.solve_ivp``.

    ``restart_at_jumps`` integrates each plan segment separately (the rate of the plan
    jumps at the segment changes; a restart there is what a careful scipy user does, and
    what the project's reference did). ``jacobian``: pass the analytic Jacobian (True) or
    let scipy use finite differences (False); LSODA uses it too.

    Returns ``{"t", "y" (len(t), 11), "nfev", "njev", "nlu"}`` with ``y`` at ``t_eval``
    (default: 121 evenly spaced times over the run).
    """
    model = Table2(p)
    t_eval, t1 = _times(model, t_eval, t_end)
    bounds = [0.0]
    if restart_at_jumps:
        bounds += [float(tj) for tj in model.plan.jump_times if 0.0 < tj < t1]
    bounds.append(t1)
    z = np.zeros(N_STATE)
    ys = np.zeros((len(t_eval), N_STATE))
    nlu = 0
    kwargs = {"jac": model.jacobian} if jacobian else {}
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        mask = (t_eval > a) & (t_eval <= b)
        # The segment end is always evaluated: it is the next segment's start.
        times = np.unique(np.concatenate([t_eval[mask], [b]]))
        sol = scipy.integrate.solve_ivp(
            model, (a, b), z, method=method, t_eval=times, rtol=rtol, atol=atol, **kwargs
        )
        if not sol.success:
            raise RuntimeError(f"solve_ivp {method} failed: {sol.message}")
        ys[mask] = sol.y.T[np.searchsorted(times, t_eval[mask])]
        z = sol.y[:, -1]
        nlu += int(sol.nlu)
    return {"t": t_eval, "y": ys, "nfev": model.nfev, "njev": model.njev, "nlu": nlu}


def fixed_step(
    p: Params = Params(),
    t_eval: np.ndarray | None = None,
    *,
    dt: float = 0.05,
    t_end: float | None = None,
) -> dict:
    """A plain NumPy fixed-step loop: linearly implicit (Rosenbrock-Euler) Euler.

    Each step solves ``(I - dt J(t_n, z_n)) dz = dt f(t_{n+1}, z_n)`` with the analytic
    Jacobian, ``z_{n+1} = z_n + dz``: first order, L-stable (no step limit from the
    -6e4 1/s eigenvalue; an explicit method would need ``dt < 2/6e4 = 3.3e-5 s``, i.e.
    1.5e8 steps). The step ``dt`` is chosen for accuracy, not stability. Saves by linear
    interpolation at ``t_eval``.
    """
    model = Table2(p)
    t_eval, t1 = _times(model, t_eval, t_end)
    n = int(math.ceil(t1 / dt))
    grid = np.linspace(0.0, t1, n + 1)
    # Put the plan's segment changes on the grid, so no step straddles a jump.
    grid = np.unique(np.concatenate([grid, [tj for tj in model.plan.jump_times if tj < t1]]))
    z = np.zeros(N_STATE)
    ys = np.empty((len(t_eval), N_STATE))
    k = 0
    eye = np.eye(N_STATE)
    while k < len(t_eval) and t_eval[k] <= grid[0]:
        ys[k] = z
        k += 1
    for i in range(len(grid) - 1):
        t, h = grid[i], grid[i + 1] - grid[i]
        # The plan is evaluated at the step's end, as its left limit: a step ending on a
        # segment change (or on the plan's end) belongs to the segment it leaves.
        t_end = t + h * (1 - 1e-9)
        jac = model.jacobian(t_end, z)
        dz = np.linalg.solve(eye - h * jac, h * model(t_end, z))
        z_new = z + dz
        while k < len(t_eval) and t_eval[k] <= grid[i + 1] + 1e-12:
            w = (t_eval[k] - t) / h
            ys[k] = (1 - w) * z + w * z_new
            k += 1
        z = z_new
    return {"t": t_eval, "y": ys, "nfev": model.nfev, "njev": model.njev, "nsteps": len(grid) - 1}


def timed(fn, *args, **kwargs) -> tuple[float, dict]:
    """Wall time (s) of one call and its result."""
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return time.perf_counter() - start, out


if __name__ == "__main__":
    import pathlib
    import sys

    ref_path = pathlib.Path(__file__).resolve().parents[2] / "shared" / "reference"
    ref_path = ref_path / "table2_track.csv"
    if len(sys.argv) > 1:
        ref_path = pathlib.Path(sys.argv[1])
    model = Table2()
    z = np.linspace(0.1, 1.1, N_STATE) * 1e-2
    print("jacobian vs finite differences, max rel diff:", check_jacobian(model, 1234.5, z))
    ref = np.genfromtxt(ref_path, delimiter=",", names=True)
    dt, out = timed(solve_ivp, t_eval=ref["t"], method="Radau", rtol=1e-10, atol=1e-12)
    for i, name in enumerate(("x", "y", "theta", "vx", "vy", "omega")):
        span = np.ptp(ref[name]) or 1.0
        diff = np.max(np.abs(out["y"][:, i] - ref[name])) / span
        print(f"{name:6s} max |diff| / range = {diff:.2e}")
    print(f"Radau rtol 1e-10: {dt:.2f} s, nfev {out['nfev']}")
