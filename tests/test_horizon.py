"""The horizon problem (thesis (2.8), (3.2), (3.5), (3.7); the horizon-boundary conventions of
docs/decisions.md).

References: the objective and the auxiliary function written out in NumPy from the equations,
central finite differences for ∇Φ and ∇∇Φ, the dense Hessian for the Hessian-vector product, the
adjoint condition ∂Φ/∂q = 0 for the multipliers, and the relations between the two constraint forms.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.control.horizon import HorizonContext, HorizonProblem
from banach.costs import Power
from banach.models import LTI_APPROX_UNDER, VDP_APPROX

RNG = np.random.default_rng(11)
DT = 1e-3


# ------------------------------------------------------------------------------------------------
# problems, contexts, jitted functions (module scope: each compiles once)
# ------------------------------------------------------------------------------------------------
class Case:
    """A problem with its jitted functions and NumPy reference pieces."""

    def __init__(self, problem, ctx, f_np, costs_np):
        self.p, self.ctx, self.f_np, self.costs_np = problem, ctx, f_np, costs_np
        self.objective = _jit(problem, "objective")
        self.lagrangian = _jit(problem, "lagrangian")
        self.grad = _jit(problem, "grad")
        self.hvp = _jit(problem, "hvp")
        self.hessian = _jit(problem, "hessian")
        self.constraints = _jit(problem, "constraints")
        self.position_residual = _jit(problem, "position_residual")
        self.shoot = _jit(problem, "shoot")
        self.multipliers = _jit(problem, "multipliers")
        self.trajectory = _jit(problem, "trajectory")


def _jit(problem, name):
    """jax.jit of a method, closing over the problem (its Python-float cost parameters stay
    static)."""
    method = getattr(problem, name)
    return jax.jit(lambda *args: method(*args))


def power_np(e, A, alpha, eps=1e-6):
    """The documented smoothed power ((e/A)² + ε²)^(α/2) − ε^α (banach.costs.Power), in NumPy."""
    s = np.asarray(e) / A
    return (s * s + eps * eps) ** (alpha / 2) - eps**alpha


def lti_f_np(t, x, u):  # approximate model (1, 4): ẋ = −x + 4u
    return -1.0 * x + 4.0 * u


def vdp_f_np(t, x, xd, u):  # approximate model, Table 3.1
    m, k, b, d, c, e = 2.0, 130.0, 1.5, 1.3, 0.8, 1.5
    return (-k * x - b * (x**2 - d) * xd - c * x**3 + e * u) / m


N_LTI, N_VDP = 6, 8  # the vdP horizon has G = N + 2 = 10 grid points (thesis §3.4)


@pytest.fixture(scope="module")
def lti():
    p = HorizonProblem(
        model=LTI_APPROX_UNDER,
        dt=DT,
        horizon=N_LTI,
        tracking=Power(1.1, 1.0),
        control=Power(5e-3, 2.0),
        terminal=Power(2.5e-2, 8.0),
        control_weight=1.0,
    )
    t = 0.3 + DT * np.arange(N_LTI + 1)
    ctx = HorizonContext(jnp.asarray(0.3), jnp.array([0.2]), jnp.asarray(np.sin(2 * t))[:, None])
    costs = dict(track=(1.1, 1.0), control=(5e-3, 2.0), terminal=(2.5e-2, 8.0), B=1.0)
    return Case(p, ctx, lti_f_np, costs)


def _vdp_problem(form):
    return HorizonProblem(
        model=VDP_APPROX,
        dt=DT,
        horizon=N_VDP,
        tracking=Power(0.5, 6.1),
        control=Power(100.0, 8.0),
        control_weight=100.0,
        constraint_form=form,
    )


@pytest.fixture(scope="module")
def vdp_ctx():
    t = 0.1 + DT * np.arange(N_VDP + 2)
    return HorizonContext(
        jnp.asarray(0.1), jnp.array([0.25, 1.5]), jnp.asarray(0.4 * np.sin(3 * t) + 0.1)[:, None]
    )


@pytest.fixture(scope="module")
def vdp_pos(vdp_ctx):
    return Case(
        _vdp_problem("position"),
        vdp_ctx,
        vdp_f_np,
        dict(track=(0.5, 6.1), control=(100.0, 8.0), B=100.0),
    )


@pytest.fixture(scope="module")
def vdp_der(vdp_ctx):
    return Case(
        _vdp_problem("derivative"),
        vdp_ctx,
        vdp_f_np,
        dict(track=(0.5, 6.1), control=(100.0, 8.0), B=100.0),
    )


def random_z(case, near_feasible=False):
    """A random z on the problem's scales (errors ~ the format parameters, λ ~ 1)."""
    p, ctx = case.p, case.ctx
    N, n = p.horizon, p.n
    k = p.order
    if p.order == 1:
        v = 5e-3 * RNG.normal(size=(N, 1))
    else:
        v = 60.0 + 20.0 * RNG.normal(size=(N, 1))
    if near_feasible:
        q = np.asarray(case.shoot(jnp.asarray(v), ctx)) + 1e-6 * RNG.normal(size=(N, n))
    else:
        q = np.asarray(ctx.y_nom[k:]) + 0.02 * RNG.normal(size=(N, n))
    lam = RNG.normal(size=(N, n))
    return jnp.asarray(np.concatenate([q.ravel(), v.ravel(), lam.ravel()]))


# ------------------------------------------------------------------------------------------------
# NumPy references of (2.8)/(3.5)/(3.7)
# ------------------------------------------------------------------------------------------------
def np_grid(case, z):
    p, ctx = case.p, case.ctx
    N, k = p.horizon, p.order
    z = np.asarray(z)
    q_free, v, lam = z[:N], z[N : 2 * N], z[2 * N :]
    x0 = np.asarray(ctx.x0)
    fixed = [x0[0]] if k == 1 else [x0[0], x0[0] + DT * x0[1]]  # q_1 = q_0 + Δt q̇_0
    return np.concatenate([fixed, q_free]), v, lam


def np_objective(case, z):
    p, ctx, c = case.p, case.ctx, case.costs_np
    q, u, _ = np_grid(case, z)
    k = p.order
    err = np.asarray(ctx.y_nom)[:, 0] - q
    free = err[k:]  # only the free points (the fixed ones are a constant)
    if "terminal" in c:  # running tracking on free points except the last, terminal on the last
        track = np.sum(power_np(free[:-1], *c["track"])) + power_np(free[-1], *c["terminal"])
    else:
        track = np.sum(power_np(free, *c["track"]))
    return track + c["B"] * np.sum(power_np(u, *c["control"]))


def np_constraints(case, z, form="position"):
    p, ctx = case.p, case.ctx
    q, u, _ = np_grid(case, z)
    t0 = float(ctx.t0)
    out = []
    for j in range(p.horizon):
        t = t0 + j * DT
        if p.order == 1:  # (2.8): q_{j+1} − q_j − Δt f̌(q_j, u_j)
            d, f = q[j + 1] - q[j], case.f_np(t, q[j], u[j])
        else:  # (3.5): q_{j+2} − 2q_{j+1} + q_j − Δt² f̌(q_j, (q_{j+1} − q_j)/Δt, u_j)
            d, f = q[j + 2] - 2 * q[j + 1] + q[j], case.f_np(t, q[j], (q[j + 1] - q[j]) / DT, u[j])
        out.append(d - DT**p.order * f if form == "position" else f - d / DT**p.order)
    return np.array(out)


def np_lagrangian(case, z, form="position"):
    _, _, lam = np_grid(case, z)
    return np_objective(case, z) + np.sum(lam * np_constraints(case, z, form))


def central_gradient(f, z, rel_step=1e-6):
    z = np.asarray(z, dtype=float)
    g = np.empty_like(z)
    for i in range(z.size):
        h = rel_step * max(1.0, abs(z[i]))
        zp, zm = z.copy(), z.copy()
        zp[i] += h
        zm[i] -= h
        g[i] = (f(zp) - f(zm)) / (2 * h)
    return g


# ------------------------------------------------------------------------------------------------
# layout, fixed points, shooting
# ------------------------------------------------------------------------------------------------
def test_layout(lti, vdp_pos):
    assert lti.p.sizes == (N_LTI, N_LTI, N_LTI) and lti.p.size == 3 * N_LTI
    assert vdp_pos.p.sizes == (N_VDP, N_VDP, N_VDP) and vdp_pos.p.order == 2
    z = random_z(lti)
    q, v, lam = lti.p.split(z)
    assert q.shape == v.shape == lam.shape == (N_LTI, 1)
    np.testing.assert_array_equal(lti.p.join(q, v, lam), z)


def test_fixed_points(lti, vdp_pos):
    x0 = jnp.array([0.25, 1.5])
    fp = vdp_pos.p.fixed_points(x0)
    assert fp.shape == (2, 1)
    np.testing.assert_allclose(fp[:, 0], [0.25, 0.25 + DT * 1.5], rtol=1e-15)  # q_1 = q_0 + Δt q̇_0
    np.testing.assert_array_equal(lti.p.fixed_points(jnp.array([0.2]))[:, 0], [0.2])


@pytest.mark.parametrize("name", ["lti", "vdp_pos", "vdp_der"])
def test_shoot_is_feasible(name, request):
    case = request.getfixturevalue(name)
    p, ctx = case.p, case.ctx
    v = jnp.asarray(random_z(case)[p.sizes[0] : p.sizes[0] + p.sizes[1]].reshape(p.horizon, p.n_u))
    q = case.shoot(v, ctx)
    assert q.shape == (p.horizon, p.n)
    z = p.join(q, v, jnp.zeros((p.horizon, p.n)))
    assert float(jnp.max(jnp.abs(case.position_residual(z, ctx)))) <= 1e-12
    # and against the NumPy constraints
    assert np.max(np.abs(np_constraints(case, z))) <= 1e-12
    # the shot positions are an explicit-Euler simulation of the approximate model
    qs, x = [], np.asarray(ctx.x0, dtype=float)
    for j in range(p.horizon):
        t = float(ctx.t0) + j * DT
        if p.order == 1:
            x = x + DT * case.f_np(t, x, float(v[j, 0]))
            qs.append(x[0])
        else:
            x = x + DT * np.array([x[1], case.f_np(t, x[0], x[1], float(v[j, 0]))])
            qs.append(x[0] + DT * x[1])  # q_{j+2} = q_{j+1} + Δt q̇_{j+1}
    np.testing.assert_allclose(q[:, 0], qs, rtol=1e-12, atol=1e-13)


# ------------------------------------------------------------------------------------------------
# objective, auxiliary function and derivatives
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["lti", "vdp_pos", "vdp_der"])
def test_objective_and_lagrangian_vs_numpy(name, request):
    case = request.getfixturevalue(name)
    form = case.p.constraint_form
    for _ in range(3):
        z = random_z(case)
        obj = float(case.objective(z, case.ctx))
        np.testing.assert_allclose(obj, np_objective(case, z), rtol=1e-12)
        np.testing.assert_allclose(
            case.constraints(z, case.ctx)[:, 0],
            np_constraints(case, z, form),
            rtol=1e-10,
            atol=1e-12 * (1e6 if form == "derivative" else 1.0),
        )
        np.testing.assert_allclose(
            float(case.lagrangian(z, case.ctx)), np_lagrangian(case, z, form), rtol=1e-11, atol=1e-9
        )
        assert obj > 0


def test_terminal_convention(lti):
    """With a terminal term the last point has only h_T; the running term covers the others."""
    p, ctx = lti.p, lti.ctx
    z = random_z(lti)
    q, _, _ = p.split(z)
    err = np.asarray(ctx.y_nom[1:, 0]) - np.asarray(q[:, 0])
    u = np.asarray(p.split(z)[1][:, 0])
    expected = (
        np.sum(power_np(err[:-1], 1.1, 1.0))
        + power_np(err[-1], 2.5e-2, 8.0)
        + np.sum(power_np(u, 5e-3, 2.0))
    )
    np.testing.assert_allclose(float(lti.objective(z, ctx)), expected, rtol=1e-12)
    # the smoothed power is |e/A|^α up to its documented bound ε^α per α = 1 term
    exact = np.sum(np.abs(err[:-1] / 1.1)) + np.abs(err[-1] / 2.5e-2) ** 8 + np.sum((u / 5e-3) ** 2)
    assert abs(float(lti.objective(z, ctx)) - exact) <= (N_LTI - 1) * 1e-6 + 1e-12 * exact


@pytest.mark.parametrize("name", ["lti", "vdp_pos", "vdp_der"])
def test_grad_vs_central_differences(name, request):
    case = request.getfixturevalue(name)
    z = random_z(case, near_feasible=case.p.constraint_form == "derivative")
    g = np.asarray(case.grad(z, case.ctx))
    f = lambda zz: float(case.lagrangian(jnp.asarray(zz), case.ctx))
    g_fd = central_gradient(f, z)
    scale = np.max(np.abs(g))
    np.testing.assert_allclose(g, g_fd, rtol=1e-6, atol=1e-6 * scale)
    # ∂Φ/∂λ is the constraint vector
    a, b, _ = case.p.sizes
    np.testing.assert_allclose(
        g[a + b :], np.ravel(case.constraints(z, case.ctx)), rtol=1e-13, atol=1e-16
    )


@pytest.mark.parametrize("name", ["lti", "vdp_pos"])
def test_hessian_and_hvp(name, request):
    case = request.getfixturevalue(name)
    z = random_z(case)
    H = np.asarray(case.hessian(z, case.ctx))
    assert H.shape == (case.p.size, case.p.size)
    np.testing.assert_allclose(H, H.T, rtol=1e-10, atol=1e-10 * np.max(np.abs(H)))
    for _ in range(3):
        w = jnp.asarray(RNG.normal(size=case.p.size))
        np.testing.assert_allclose(
            case.hvp(z, case.ctx, w),
            H @ np.asarray(w),
            rtol=1e-10,
            atol=1e-11 * np.max(np.abs(H)) * np.max(np.abs(np.asarray(w))),
        )
    # the Hessian against central differences of the autodiff gradient (columns)
    grad = lambda zz: np.asarray(case.grad(jnp.asarray(zz), case.ctx))
    z_np = np.asarray(z)
    for i in RNG.choice(case.p.size, size=5, replace=False):
        h = 1e-5 * max(1.0, abs(z_np[i]))
        zp, zm = z_np.copy(), z_np.copy()
        zp[i] += h
        zm[i] -= h
        col = (grad(zp) - grad(zm)) / (2 * h)
        np.testing.assert_allclose(H[:, i], col, rtol=1e-5, atol=1e-6 * np.max(np.abs(H)))


@pytest.mark.parametrize("name", ["lti", "vdp_pos", "vdp_der"])
def test_multipliers_solve_the_adjoint(name, request):
    case = request.getfixturevalue(name)
    p, ctx = case.p, case.ctx
    z = random_z(case)
    q, v, _ = p.split(z)
    lam = case.multipliers(q, v, ctx)
    assert lam.shape == (p.horizon, p.n)
    g = np.asarray(case.grad(p.join(q, v, lam), ctx))
    a = p.sizes[0]
    g_obj = np.asarray(case.grad(p.join(q, v, jnp.zeros_like(lam)), ctx))[
        :a
    ]  # ∂J/∂q: the scale cancelled
    assert np.max(np.abs(g[:a])) <= 1e-10 * max(1.0, np.max(np.abs(g_obj)))


# ------------------------------------------------------------------------------------------------
# the two constraint forms
# ------------------------------------------------------------------------------------------------
def test_constraint_forms_relate(vdp_pos, vdp_der, vdp_ctx):
    for _ in range(3):
        z = random_z(vdp_pos)
        c_pos = np.asarray(vdp_pos.constraints(z, vdp_ctx))
        c_der = np.asarray(vdp_der.constraints(z, vdp_ctx))
        # derivative form = −(position form)/Δt^k, k = 2
        np.testing.assert_allclose(
            c_der, -c_pos / DT**2, rtol=1e-9, atol=1e-9 * np.max(np.abs(c_der))
        )
        # position_residual is the position form whatever the problem's form
        r_pos = np.asarray(vdp_pos.position_residual(z, vdp_ctx))
        r_der = np.asarray(vdp_der.position_residual(z, vdp_ctx))
        np.testing.assert_array_equal(r_pos, c_pos)
        np.testing.assert_allclose(r_der, r_pos, rtol=1e-9, atol=1e-15)
        # the objective does not depend on the form
        assert float(vdp_pos.objective(z, vdp_ctx)) == float(vdp_der.objective(z, vdp_ctx))


def test_lti_derivative_form_relation(lti):
    p2 = HorizonProblem(
        model=lti.p.model,
        dt=DT,
        horizon=N_LTI,
        tracking=lti.p.tracking,
        control=lti.p.control,
        terminal=lti.p.terminal,
        constraint_form="derivative",
    )
    z = random_z(lti)
    c_pos = np.asarray(lti.constraints(z, lti.ctx))
    c_der = np.asarray(p2.constraints(z, lti.ctx))
    np.testing.assert_allclose(c_der, -c_pos / DT, rtol=1e-9, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# trajectory for the RHC loops
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["lti", "vdp_pos"])
def test_trajectory(name, request):
    case = request.getfixturevalue(name)
    p, ctx = case.p, case.ctx
    N, k = p.horizon, p.order
    z = random_z(case)
    states, u, nominal = case.trajectory(z, ctx)
    assert states.shape == (N + 1, k) and u.shape == (N, 1) and nominal.shape == (N, k + 1, 1)
    q, _, _ = np_grid(case, z)
    np.testing.assert_allclose(states[:, 0], q[: N + 1], rtol=1e-15)
    if k == 2:
        np.testing.assert_allclose(states[:, 1], np.diff(q)[: N + 1] / DT, rtol=1e-12)
    np.testing.assert_array_equal(u, p.split(z)[1])
    np.testing.assert_array_equal(nominal[:, :k, 0], states[:N])
    # the highest derivative is the approximate model's response f̌(t_j, x_j, u_j)
    t = float(ctx.t0) + DT * np.arange(N)
    states_np, u_np = np.asarray(states), np.asarray(u[:, 0])
    if k == 1:
        f = [case.f_np(t[j], states_np[j, 0], u_np[j]) for j in range(N)]
    else:
        f = [case.f_np(t[j], states_np[j, 0], states_np[j, 1], u_np[j]) for j in range(N)]
    np.testing.assert_allclose(nominal[:, k, 0], f, rtol=1e-12, atol=1e-12)
    # at a feasible point it equals the constraint's k-th difference / Δt^k
    zf = p.join(case.shoot(u, ctx), u, jnp.zeros((N, 1)))
    _, _, nom_f = case.trajectory(zf, ctx)
    qf, _, _ = np_grid(case, zf)
    dk = np.diff(qf, n=k)[:N] / DT**k
    np.testing.assert_allclose(nom_f[:, k, 0], dk, rtol=1e-8, atol=1e-8)


# ------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------
def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match="horizon=0"):
        HorizonProblem(
            model=LTI_APPROX_UNDER,
            dt=DT,
            horizon=0,
            tracking=Power(1.0, 2.0),
            control=Power(1.0, 2.0),
        )
    with pytest.raises(ValueError, match="constraint_form='x'"):
        HorizonProblem(
            model=LTI_APPROX_UNDER,
            dt=DT,
            horizon=3,
            tracking=Power(1.0, 2.0),
            control=Power(1.0, 2.0),
            constraint_form="x",
        )
