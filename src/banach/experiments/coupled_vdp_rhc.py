"""Experiment ``coupled-vdp-rhc`` — thesis §3.6 (its ref [A.6]): the FPI horizon optimiser on
two nonlinearly coupled van der Pol oscillators, against the single oscillator.

The thesis reports only the outcome: the Jacobian-free idea "was further extended in [A.6] for
Multiple Degree of Freedom, Higher Order Dynamical Systems (two coupled van der Pol oscillators)
and found to be less successful", explained by "the very rich spectrum of the matrix that
determines the possible convergence and divergence: ... for a satisfactorily long horizon very
big matrices are obtained the spectrum of which 'cannot be kept under control'". The model is
ours (:mod:`banach.models.coupled_vdp`: two copies of (3.4) with Table 3.1's parameters, coupled by
κΔ + γΔ³), every other setting is §3.7's (the σ variant's own section): adaptive RHC with the
horizon (3.5) on the approximate model, G = 12 grid points (N = 10 control steps: 20 free
positions, 20 controls, 20 multipliers — 60 variables against the single oscillator's 30), the
tamed tracking term (3.14) A_x = 0.6 m, α_x = 6, M = 0.6, W = 0.1 m, the control term
B_u·|u/A_u|^α_u (A_u = 100 N, α_u = 8, B_u = 100), u_ini = 50 N, φ(ξ) = ξ/2 + 0.3, A_opt = −2.5e-2,
12 inner iterations, the PD law Λ = 2 1/s deformed by Dineva's transformation A_track = −0.5 from
the 2nd horizon on.

Runs: ``coupled-sigma`` (FPI-σ (3.12), the Jacobian-free form §3.6 extended to the coupled
oscillators), ``uncoupled-sigma`` (the control: the same two oscillators and forces with the
coupling off, κ = γ = 0 in all three plants) and ``single-sigma`` (the single van der Pol oscillator
of §3.7 with the same settings: vdp-sigma-rhc's ``sigma-ax6``) as the comparison. The nominal comes
from the generator parameter set under constant forces (F1_gen, F2_gen) = (300, 150) N from rest
(the single oscillator: F1_gen, as §3.4). After each run every horizon is solved by the reference
NLP solver from the FPI's start, and the full spectrum of ∇∇Φ (hence of JᵀJ = (∇∇Φ)²) is taken at
the initial iterates of a sample of horizons: its spread, its signs and the share of directions the
σ and the Jᵀ steps cannot contract in their budget — the thesis's explanation, measured. At Δt =
1e-3 the coupling enters ∇∇Φ only through Δt²·f of the constraints, so the coupled Hessian is nearly
two single-oscillator blocks; a coupling sweep (the approximate model's κ, γ × 0 … 10⁴ at
coupled-sigma's sampled horizons) shows from which strength it changes the spectrum.
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from .. import plotting
from ..batch import batched
from ..control.adaptive import AdaptiveController
from ..control.fpi import FPISigma, Recorded
from ..control.horizon import HorizonContext, HorizonProblem
from ..control.rhc import RecedingHorizon
from ..control.solvers import ReferenceNLP
from ..costs import Power, Tamed
from ..fpt import Dineva
from ..integrate import get_integrator, simulate_open_loop
from ..models.coupled_vdp import CoupledVanDerPol
from ..models.vanderpol import VDP_APPROX, VDP_EXACT, VDP_GENERATOR
from ..tracking import TrackingLaw
from .base import BadInput, Experiment, ExperimentResult, Param, claim
from .common import SIGMA_RHC_PARAMS as SIGMA_PARAMS
from .common import PHIS, _med, evaluate_run, f64, fig_reference, fig_tracking, ratio

RUNS = ("coupled-sigma", "uncoupled-sigma", "single-sigma", "strong-coupled-sigma")
#: factors on the approximate model's coupling (κ, γ) of the Hessian probe at coupled-sigma's
#: sampled horizons (0: coupling off; docs/output.md, "coupled-vdp-rhc")
COUPLING_SCALES = (0.0, 1.0, 10.0, 100.0, 1e3, 1e4)
#: the coupling "matters" in the spectrum from this widening of its spread on (decades)
SPREAD_MATTERS = 0.1
#: Table 3.1's oscillator parameters (exact, approximate, generator)
OSCILLATORS = {"exact": VDP_EXACT, "approx": VDP_APPROX, "gen": VDP_GENERATOR}


def coupled_plant(p: dict, which: str, scale: float = 1.0) -> CoupledVanDerPol:
    """Two Table 3.1 oscillators of parameter set ``which`` with the coupling of the parameters,
    κ and γ × ``scale`` (0: two independent oscillators)."""
    o = OSCILLATORS[which]
    return CoupledVanDerPol(
        m=o.m,
        k=o.k,
        b=o.b,
        d=o.d,
        c=o.c,
        e=o.e,
        kappa=jnp.asarray(p[f"kappa_{which}"] * scale, dtype=jnp.float64),
        gamma=jnp.asarray(p[f"gamma_{which}"] * scale, dtype=jnp.float64),
    )


def spectrum_metrics(w: np.ndarray, A: float, slope: float, n_iter: int) -> dict:
    """Per-horizon statistics of the eigenvalues ``w`` (rows: horizons) of ∇∇Φ, medians over rows.

    ``spread_log10``: log10(max|w|/min|w|); ``negative_fraction``: share of negative
    eigenvalues; near a stationary point a fixed-σ step multiplies the component along an
    eigenvector by 1 + A·φ'·σ·w, so ``sigma_expanding_fraction`` is the share with
    |1 + A·φ'·w| > 1 (σ = +1; for σ = −1 the other sign), ``sigma_slow_fraction`` the share the σ
    budget cannot move (n_iter·|A|·φ'·|w| < 1); the Jᵀ step multiplies by 1 − |A|·φ'·w²:
    ``jt_unstable_fraction`` (|A|·φ'·w² > 2) and ``jt_slow_fraction`` (n_iter·|A|·φ'·w² < 1, the
    stagnation floor's directions).
    """
    aw = np.abs(w)
    rate = abs(A) * slope
    rows = {
        "spread_log10": np.log10(aw.max(axis=1) / np.maximum(aw.min(axis=1), 1e-300)),
        "negative_fraction": np.mean(w < 0, axis=1),
        "sigma_expanding_fraction": np.mean(np.abs(1 + A * slope * w) > 1, axis=1),
        "sigma_slow_fraction": np.mean(n_iter * rate * aw < 1, axis=1),
        "jt_unstable_fraction": np.mean(rate * w * w > 2, axis=1),
        "jt_slow_fraction": np.mean(n_iter * rate * w * w < 1, axis=1),
        "eig_abs_max": aw.max(axis=1),
        "eig_abs_min": aw.min(axis=1),
    }
    return {f"spectrum_{k}": _med(v) for k, v in rows.items()} | {"spectrum_dim": float(w.shape[1])}


def _hessian_eigenvalues(problem, t0, x0, y_nom, z):
    """All eigenvalues of ∇∇Φ at the point ``z`` of the horizon (t0, x0, y_nom) — dense, a
    diagnostic."""
    return jnp.linalg.eigvalsh(problem.hessian(z, HorizonContext(t0, x0, y_nom)))


#: the eigenvalues over many horizons, in chunks that keep jaxlib's batched eigh inline
#: (banach.batch)
_eigenvalues = batched(_hessian_eigenvalues, in_axes=(None, 0, 0, 0, 0))


def _coupling_probe(problem, uncoupled, solver, labels, t0, x0, y_nom, z_start):
    """At the initial iterate that ``solver`` builds for ``problem`` from ``z_start`` (positions
    shot with the problem's model): the eigenvalues of ∇∇Φ, the coupling's share of it
    ‖∇∇Φ − ∇∇Φ_uncoupled‖_F/‖∇∇Φ_uncoupled‖_F (the same point, the model's coupling off) and the
    share of its cross-oscillator entries ‖H_cross‖_F/‖H‖_F (``labels``: each variable's
    oscillator)."""
    ctx = HorizonContext(t0, x0, y_nom)
    z = solver.start(problem, ctx, z_start)
    H = problem.hessian(z, ctx)
    H0 = uncoupled.hessian(z, ctx)
    cross = labels[:, None] != labels[None, :]
    return (
        jnp.linalg.eigvalsh(H),
        jnp.linalg.norm(H - H0) / jnp.linalg.norm(H0),
        jnp.linalg.norm(jnp.where(cross, H, 0.0)) / jnp.linalg.norm(H),
    )


#: over the sampled horizons, in chunks that keep the batched eigh inline (banach.batch)
_coupling_probes = batched(_coupling_probe, in_axes=(None, None, None, None, 0, 0, 0, 0))


def coupling_sweep(p: dict, solver, rep: dict, idx: np.ndarray, scales=COUPLING_SCALES) -> dict:
    """The Hessian probe at the horizons ``idx`` of a coupled run's reports ``rep``, for the
    approximate model's coupling × each of ``scales``: {scale: (eigenvalues (H, dim), coupling
    share (H,), cross share (H,))} (:func:`_coupling_probe`)."""
    args = tuple(jnp.asarray(np.asarray(rep[k])[idx]) for k in ("t0", "x0", "y_nom", "z_start"))
    base = CoupledVdpRhc().problem(p, coupled_plant(p, "approx", 0.0))
    N, n = base.horizon, 2
    dof = jnp.tile(jnp.arange(n, dtype=jnp.float64), (N, 1))
    labels = base.join(dof, jnp.tile(jnp.arange(n, dtype=jnp.float64), (base.n_controls, 1)), dof)
    out = {}
    for scale in scales:
        problem = CoupledVdpRhc().problem(p, coupled_plant(p, "approx", scale))
        w, share, cross = _coupling_probes(problem, base, solver, labels, *args)
        out[scale] = (np.asarray(w), np.asarray(share), np.asarray(cross))
    return out


def _spread(w: np.ndarray) -> float:
    aw = np.abs(w)
    return _med(np.log10(aw.max(axis=1) / np.maximum(aw.min(axis=1), 1e-300)))


def _status(run, params) -> str:
    """'completed every horizon', or where a diverged run stopped (horizon, time, what)."""
    d = run.diverged_at
    if run.status != "diverged" or not d:
        return "completed every horizon"
    h = d.get("horizon")
    when = f" (t = {h * params['horizon'] * params['dt']:.3g} s)" if h is not None else ""
    return (
        f"diverged at horizon {h}{when}, inner iteration {d.get('iteration')} (solver status: "
        f"{d.get('solver_status', 'n/a')})"
    )


def _fmt(x) -> str:
    """A ratio for a note: 4 significant digits, or 'n/a' where it could not be computed."""
    return "n/a" if x is None else f"{x:.4g}"


def _scale_key(scale: float) -> str:
    return f"x{scale:g}".replace("+", "")


def sample_spectrum(
    problem, rep: dict, valid_h: np.ndarray, n_sample: int
) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues of ∇∇Φ at the initial iterates of up to ``n_sample`` evenly spaced valid
    horizons."""
    idx = np.flatnonzero(valid_h)
    idx = idx[np.unique(np.linspace(0, idx.size - 1, min(n_sample, idx.size)).round().astype(int))]
    args = tuple(jnp.asarray(np.asarray(rep[k])[idx]) for k in ("t0", "x0", "y_nom", "z_start"))
    return idx, np.asarray(_eigenvalues(problem, *args))


class CoupledVdpRhc(Experiment):
    name = "coupled-vdp-rhc"
    thesis_section = "3.6"
    thesis_figures = ()
    summary = (
        "Jacobian-free sigma FPI horizon optimiser on two nonlinearly coupled van der Pol "
        "oscillators vs one"
    )
    quick_note = "simulated time 1 s instead of 10 s (x 1/10); every other parameter unchanged"
    typical_seconds = 28  # a default (docs/performance.md, "Experiment times")
    key_metrics = ("grad_norm_last", "nominal_opt_max", "opt_tracking_rms")
    dt_steps = ("horizon",)
    #: headings of docs/decisions.md
    decisions = (
        "σ rule: the step just taken, reset per horizon, flips counted between steps taken",
        "§3.7: tamed tracking term only, exact derivative, the Jᵀ comparison with the same budget",
        "The initial iterate of a horizon: the controls given, positions shot, λ = 0 "
        '(`init="shoot"`)',
        "Stagnation floor and spectrum: a diagnostic after the run",
        "Horizon lengths: G = N + 2",
        "Two van der Pol oscillators coupled by a linear-plus-cubic spring (our model)",
        "coupled-vdp-rhc: §3.7's σ settings, the single oscillator beside it",
        "coupled-vdp-rhc: the full spectrum at the initial iterates of sampled horizons",
        "coupled-vdp-rhc: the claims — what we measured",
    )
    params = (
        *(
            SIGMA_PARAMS[k]
            for k in (
                "dt",
                "horizon",
                "t_end",
                "n_iter",
                "tol",
                "A_opt",
                "phi",
                "A_track",
                "Lambda",
                "A_x",
            )
        ),
        Param("alpha_x", 6.0, "", "tracking-cost exponent (§3.7's good runs)", low=1),
        *(
            SIGMA_PARAMS[k]
            for k in (
                "M",
                "W",
                "A_u",
                "alpha_u",
                "B_u",
                "cost_eps",
                "cost_scale",
                "u_ini",
                "init",
                "opt_derivative",
            )
        ),
        Param("kappa_exact", 50.0, "N/m", "linear coupling stiffness, exact plant (our model)"),
        Param("gamma_exact", 20.0, "N/m³", "cubic coupling stiffness, exact plant (our model)"),
        Param(
            "kappa_approx", 40.0, "N/m", "linear coupling stiffness, approximate model (our model)"
        ),
        Param(
            "gamma_approx", 25.0, "N/m³", "cubic coupling stiffness, approximate model (our model)"
        ),
        Param(
            "kappa_gen", 60.0, "N/m", "linear coupling stiffness, trajectory generator (our model)"
        ),
        Param(
            "gamma_gen", 15.0, "N/m³", "cubic coupling stiffness, trajectory generator (our model)"
        ),
        Param(
            "F1_gen",
            300.0,
            "N",
            "constant force on oscillator 1 of the generator (and on the single one, §3.4)",
        ),
        Param("F2_gen", 150.0, "N", "constant force on oscillator 2 of the generator (our choice)"),
        *(SIGMA_PARAMS[k] for k in ("adaptive_from", "integrator", "reference_max_iter")),
        Param(
            "strong_coupling",
            100.0,
            "1",
            "run strong-coupled-sigma: factor on every coupling stiffness (where it enters the "
            "Hessian)",
            low=0,
        ),
        Param(
            "spectrum_horizons",
            40,
            "",
            "horizons sampled for the full spectrum of the Hessian",
            low=1,
            high=100000,
        ),
    )

    def check(self, params):
        if params["cost_eps"] == 0 and params["alpha_u"] < 2:
            raise BadInput(
                "parameter cost_eps=0.0: allowed only when alpha_u >= 2 (got "
                f"alpha_u={params['alpha_u']!r})"
            )
        steps = round(params["t_end"] / params["dt"])
        if steps < params["horizon"]:
            raise BadInput(
                f"parameter t_end={params['t_end']!r}: must cover at least one horizon "
                f"(horizon·dt = {params['horizon'] * params['dt']:g} s)"
            )

    # ------------------------------------------------------------------------------------
    def plants(self, p, run: str):
        """(exact, approximate, generator, generator forces) of ``run``: the coupled oscillators,
        the same two with the coupling off (κ = γ = 0 in all three) or × ``strong_coupling`` (in
        all three), or the single one."""
        if run == "single-sigma":
            return VDP_EXACT, VDP_APPROX, VDP_GENERATOR, (p["F1_gen"],)
        scale = {"uncoupled-sigma": 0.0, "strong-coupled-sigma": p["strong_coupling"]}.get(run, 1.0)
        return (
            coupled_plant(p, "exact", scale),
            coupled_plant(p, "approx", scale),
            coupled_plant(p, "gen", scale),
            (p["F1_gen"], p["F2_gen"]),
        )

    def problem(self, p, model):
        tracking = Tamed(f64(p["A_x"]), f64(p["alpha_x"]), f64(p["M"]), f64(p["W"]))
        return HorizonProblem(
            model=model,
            dt=p["dt"],
            horizon=p["horizon"],
            tracking=tracking,
            control=Power(p["A_u"], p["alpha_u"], eps=p["cost_eps"]),
            control_weight=p["B_u"],
            difference_tracking=p["opt_derivative"] == "differences",
            running_cost_scale=p["cost_scale"],
        )

    def run(self, params, quick, progress):
        p = params
        t_end = p["t_end"] / 10 if quick else p["t_end"]
        N = p["horizon"]
        n_h = max(round(t_end / p["dt"]) // N, 1)
        tol, fpi_loop = p["tol"], "while" if p["tol"] > 0 else "scan"
        reference = ReferenceNLP(max_iter=p["reference_max_iter"])
        phi = PHIS[p["phi"]]
        runs, raw, datasets, spectra = {}, {}, {}, {}
        compile_s = run_s = 0.0
        progress.start(len(RUNS), "coupled-vdp-rhc runs")
        for name in RUNS:
            exact, approx, gen, forces = self.plants(p, name)
            n = exact.n_dof
            u_gen = jnp.tile(jnp.asarray(forces, dtype=jnp.float64), (n_h * N + N + 4, 1))
            nominal = np.asarray(simulate_open_loop(gen, jnp.zeros(2 * n), u_gen, p["dt"]))
            problem = self.problem(p, approx)
            solver = FPISigma(
                f64(p["A_opt"]),
                phi=phi,
                n_iter=p["n_iter"],
                tol=tol,
                loop=fpi_loop,
                start_from=p["init"],
            )
            ctrl = AdaptiveController(
                approx, TrackingLaw(p["Lambda"], order=2), Dineva(f64(p["A_track"]), phi)
            )
            loop = RecedingHorizon(
                exact,
                problem,
                Recorded(solver),
                ctrl,
                adaptive=True,
                adaptive_from=p["adaptive_from"],
                step_fn=get_integrator(p["integrator"]),
            )
            r = loop.run(nominal[0], nominal[:, :n], n_h, u_init=p["u_ini"])
            res, _, cmp_s = evaluate_run(r, problem, solver, reference)
            vh = r.valid.reshape(n_h, -1).all(axis=1)
            idx, w = sample_spectrum(problem, r.reports, vh, p["spectrum_horizons"])
            res.metrics |= spectrum_metrics(w, p["A_opt"], phi.slope, p["n_iter"]) | {
                "dof": float(n)
            }
            if name == "coupled-sigma":
                t_sweep = time.perf_counter()
                sweep = coupling_sweep(p, solver, r.reports, idx) if idx.size else {}
                run_s += time.perf_counter() - t_sweep  # its compilation included
                zero = _spread(sweep[0.0][0]) if sweep else float("nan")
                for scale in COUPLING_SCALES:
                    key = _scale_key(scale)
                    if scale not in sweep:  # no valid horizon to sample (diverged at once)
                        res.metrics |= {
                            f"coupling_{key}_{m}": float("nan")
                            for m in ("spread_log10", "spread_gain", "hessian_share", "cross_share")
                        }
                        continue
                    ws, share, cross = sweep[scale]
                    res.metrics |= {
                        f"coupling_{key}_spread_log10": _spread(ws),
                        f"coupling_{key}_spread_gain": _spread(ws) - zero,
                        f"coupling_{key}_hessian_share": _med(share),
                        f"coupling_{key}_cross_share": _med(cross),
                    }
                spectra["coupling-sweep"] = sweep
            res.data = res.data.assign(
                spectrum_horizon=(
                    "spectrum_horizon",
                    np.searchsorted(np.flatnonzero(vh), idx).astype(np.int32),
                    {"units": "1", "long_name": "index (in horizon) of the sampled horizons"},
                ),
                hess_eigenvalues=(
                    ("spectrum_horizon", "eig"),
                    w,
                    {
                        "units": "1",
                        "long_name": "all eigenvalues of the Hessian of Phi at the FPI's "
                        "initial iterate (sampled horizons), ascending",
                    },
                ),
            )
            res.data = res.data.assign_coords(
                eig=("eig", np.arange(w.shape[1], dtype=np.int32), {"units": "1"})
            )
            runs[name] = res
            compile_s += r.compile_s
            run_s += r.run_s + cmp_s
            raw[name], datasets[name], spectra[name] = r, res.data, w
            progress.advance(1)
        return ExperimentResult(
            runs=runs,
            extra={"raw": raw, "datasets": datasets, "spectra": spectra},
            compile_s=compile_s,
            run_s=run_s,
        )

    # ------------------------------------------------------------------------------------
    def claims(self, result, params):
        m = {k: r.metrics for k, r in result.runs.items()}
        st = {k: r.status for k, r in result.runs.items()}
        cs, us, ss = m["coupled-sigma"], m["uncoupled-sigma"], m["single-sigma"]
        xs = m["strong-coupled-sigma"]
        out = []

        def red(x):
            return (
                f"{x['grad_norm_first']:.3g} -> {x['grad_norm_last']:.3g} (median last/first "
                f"{x['grad_last_over_first']:.3g}, per component "
                f"{x.get('grad_rms_per_component_first', float('nan')):.3g} "
                f"-> {x.get('grad_rms_per_component_last', float('nan')):.3g})"
            )

        out.append(
            claim(
                "coupled-sigma-less-successful",
                "the sigma form reduces ||grad Phi|| less on the coupled oscillators than on the "
                "single one: measured: median "
                "||grad Phi||_last/||grad Phi||_first of coupled-sigma over that of single-sigma",
                "§3.6",
                "extended ... for two coupled van der Pol oscillators and found to be less "
                "successful",
                ratio(cs["grad_last_over_first"], ss["grad_last_over_first"]),
                ">",
                1.0,
                note=f"median ||grad Phi|| first -> last: coupled {red(cs)}, single {red(ss)}, "
                f"coupling off (uncoupled-sigma, the control) {red(us)}; coupled over coupling "
                f"off: {_fmt(ratio(cs['grad_last_over_first'], us['grad_last_over_first']))}; "
                f"sigma changes: coupled {cs['sigma_changes_total']:g}, single "
                f"{ss['sigma_changes_total']:g}. With every coupling "
                f"x{params['strong_coupling']:g} (strong-coupled-sigma, where the coupling enters "
                f"the Hessian): {red(xs)}, max |x_N - x_opt| {xs['nominal_opt_max']:.3g} m, "
                + _status(result.runs["strong-coupled-sigma"], params)
                + ". Run status: "
                + ", ".join(f"{n} {st[n]}" for n in RUNS),
            )
        )
        sp = "spectrum_spread_log10"
        gains = {sc: cs[f"coupling_{_scale_key(sc)}_spread_gain"] for sc in COUPLING_SCALES[1:]}
        matters = [sc for sc, g in gains.items() if np.isfinite(g) and g >= SPREAD_MATTERS]
        sweep_note = (
            "coupling sweep at coupled-sigma's sampled horizons (the approximate model's kappa, "
            "gamma x scale, positions shot with it): "
            + ", ".join(
                f"x{sc:g}: spread 10^{cs[f'coupling_{_scale_key(sc)}_spread_log10']:.4g} "
                f"(+{gains[sc]:.3g} decades over coupling off), coupling's share of the Hessian "
                f"{cs[f'coupling_{_scale_key(sc)}_hessian_share']:.2g}"
                for sc in COUPLING_SCALES[1:]
            )
            + f"; coupling off (x0): spread 10^{cs['coupling_x0_spread_log10']:.4g}; the coupling "
            f"widens the spread by >= {SPREAD_MATTERS:g} decade from x"
            + (f"{matters[0]:g}" if matters else " (no swept scale)")
            + " on"
        )
        out.append(
            claim(
                "coupled-spectrum-richer",
                "the Hessian of Phi of the coupled horizon has a wider spectrum than the single "
                "oscillator's: measured: median "
                "log10(max|eig|/min|eig|) at the initial iterates, coupled minus single",
                "§3.6",
                "the very rich spectrum of the matrix that determines the possible convergence "
                "and divergence ... "
                "'cannot be kept under control'",
                cs[sp] - ss[sp] if np.isfinite(cs[sp]) and np.isfinite(ss[sp]) else None,
                ">",
                0.0,
                note=f"coupled minus coupling off (uncoupled-sigma's own run): "
                f"{cs[sp] - us[sp]:.3g} decades; "
                + sweep_note
                + "; "
                + "; ".join(
                    f"{n}: dim {m[n]['spectrum_dim']:.0f}, spread 10^{m[n][sp]:.4g}, |eig| "
                    f"{m[n]['spectrum_eig_abs_min']:.3g}"
                    f"..{m[n]['spectrum_eig_abs_max']:.3g}, negative "
                    f"{m[n]['spectrum_negative_fraction']:.3g}, expanding under "
                    f"sigma = +1 {m[n]['spectrum_sigma_expanding_fraction']:.3g}, too slow for "
                    "the sigma budget "
                    f"{m[n]['spectrum_sigma_slow_fraction']:.3g}, too slow for a J^T budget "
                    f"{m[n]['spectrum_jt_slow_fraction']:.3g}, "
                    f"J^T-unstable {m[n]['spectrum_jt_unstable_fraction']:.3g}"
                    for n in RUNS
                ),
            )
        )
        g1 = gains[1.0]
        out.append(
            claim(
                "coupling-negligible-in-hessian",
                "at the model's coupling (x1) and dt the coupling hardly enters the Hessian of "
                "Phi: it widens the spread of the spectrum by less than "
                f"{SPREAD_MATTERS:g} decade over the coupling-off Hessian at the same initial "
                "iterates (the coupled Hessian is two single-oscillator blocks); measured: "
                "|spread(x1) - spread(x0)| [decades]",
                "§3.6",
                "the very rich spectrum of the matrix ... for satisfactorily long horizon very "
                "big matrices are obtained",
                abs(g1) if np.isfinite(g1) else None,
                "<",
                SPREAD_MATTERS,
                kind="check",
                note=f"the coupling's share ||H - H_off||_F/||H_off||_F at x1 "
                f"{cs['coupling_x1_hessian_share']:.2g}, cross-oscillator entries "
                f"{cs['coupling_x1_cross_share']:.2g} of ||H||_F: the model's response enters "
                "the position-form constraints as dt^2 f, so the coupling weighs about "
                f"kappa dt^2/m = {params['kappa_approx'] * params['dt'] ** 2 / VDP_APPROX.m:.2g} "
                "against the unit second difference; " + sweep_note,
            )
        )
        out.append(
            claim(
                "coupled-sigma-x-opt-within-A_x",
                "does it work: on the coupled oscillators the sigma form keeps max |x_N - x_opt| "
                "(both oscillators) within A_x",
                "§3.6 (and §3.7, Fig 3.17 for the single oscillator)",
                "found to be less successful",
                cs["nominal_opt_max"],
                "<=",
                params["A_x"],
                note=f"max |x_N - x_opt|: coupled {cs['nominal_opt_max']:.3g} m, single "
                f"{ss['nominal_opt_max']:.3g} m; largest "
                f"constraint residual {cs['constraint_residual_max']:.3g} / "
                f"{ss['constraint_residual_max']:.3g} m; "
                f"RMS(x_opt - x) {cs['opt_tracking_rms']:.3g} / {ss['opt_tracking_rms']:.3g} m; "
                "the reference optimum's "
                "max distance from the nominal "
                f"{cs.get('reference_nominal_max', float('nan')):.3g} / "
                f"{ss.get('reference_nominal_max', float('nan')):.3g} m (coupled / single)",
            )
        )
        return out

    # ------------------------------------------------------------------------------------
    def figures(self, result, params, outdir):
        raw, ds = result.extra["raw"], result.extra["datasets"]
        figs = []
        for i in range(2):
            figs.append(
                fig_tracking(
                    f"coupled-sigma (oscillator {i + 1})",
                    raw["coupled-sigma"],
                    ds["coupled-sigma"].isel(dof=i),
                    outdir / f"tracking_coupled-sigma_osc{i + 1}.png",
                    f"Coupled van der Pol, run coupled-sigma, oscillator {i + 1}",
                    None,
                    eig="hess",
                )
            )
        figs.append(
            fig_tracking(
                "single-sigma",
                raw["single-sigma"],
                ds["single-sigma"],
                outdir / "tracking_single-sigma.png",
                "Single van der Pol, run single-sigma (the comparison; thesis Fig 3.17's setting)",
                None,
                eig="hess",
            )
        )
        figs.append(self._fig_spectrum(result, params, outdir / "spectrum.png"))
        figs.append(self._fig_coupling(result, outdir / "coupling_sweep.png"))
        figs.append(
            fig_reference(
                result,
                RUNS,
                outdir / "reference_comparison.png",
                "FPI points against the reference optimum (beyond the thesis)",
            )
        )
        return figs

    def _fig_coupling(self, result, path):
        m = {k: r.metrics for k, r in result.runs.items()}
        cs = m["coupled-sigma"]
        scales = np.array(COUPLING_SCALES[1:])

        def col(what):
            return np.array([cs[f"coupling_{_scale_key(sc)}_{what}"] for sc in scales])

        fig, ax = plotting.grid(
            1,
            2,
            "Where the coupling enters the Hessian of Phi: the approximate model's coupling "
            "x scale, at coupled-sigma's sampled horizons",
            size=(12.0, 4.5),
        )
        a = ax[0, 0]
        a.semilogx(scales, col("spread_log10"), "o-", color="tab:red", label="coupled, x scale")
        for name, colour, label in (
            ("uncoupled-sigma", "tab:orange", "coupling off (its own run)"),
            ("single-sigma", "tab:blue", "single oscillator (its own run)"),
        ):
            a.axhline(m[name]["spectrum_spread_log10"], color=colour, ls="--", lw=1, label=label)
        a.axhline(cs["coupling_x0_spread_log10"], color="k", ls=":", lw=1, label="x0 (same points)")
        a.set(
            xlabel="coupling scale (x kappa, gamma of the model) [1]",
            ylabel="median log10 max|eig|/min|eig|",
            title="spread of the spectrum",
        )
        a.legend(fontsize=7)
        a = ax[0, 1]
        a.loglog(
            scales, col("hessian_share"), "o-", color="tab:red", label="||H - H_off|| / ||H_off||"
        )
        a.loglog(
            scales,
            col("cross_share"),
            "s--",
            color="tab:purple",
            label="cross-oscillator ||H_12|| / ||H||",
        )
        a.set(
            xlabel="coupling scale (x kappa, gamma of the model) [1]",
            ylabel="Frobenius-norm share [1]",
            title="the coupling's share of the Hessian (medians)",
        )
        a.legend(fontsize=7)
        plotting.save(fig, path)
        return {
            "file": path.name,
            "thesis_figure": None,
            "caption": "The coupling strength swept at the coupled run's sampled horizons (the "
            "FPI's initial iterates, positions shot with each model): the spread of the "
            "Hessian's spectrum against the coupling-off and single-oscillator runs, and the "
            "coupling's share of the Hessian.",
        }

    def _fig_spectrum(self, result, params, path):
        sp, ds = result.extra["spectra"], result.extra["datasets"]
        fig, ax = plotting.grid(
            2,
            2,
            "Spectrum of the Hessian of Phi: coupled van der Pol (coupling x1, off, "
            f"x{params['strong_coupling']:g}) vs single (thesis §3.6)",
        )
        colors = {
            "coupled-sigma": "tab:red",
            "uncoupled-sigma": "tab:orange",
            "single-sigma": "tab:blue",
            "strong-coupled-sigma": "tab:purple",
        }
        A, slope, n_it = params["A_opt"], PHIS[params["phi"]].slope, params["n_iter"]
        a = ax[0, 0]
        for name in (
            n for n in RUNS if sp[n].shape[0]
        ):  # a run diverged at once has no sampled horizon
            w = sp[name][sp[name].shape[0] // 2]
            a.plot(
                np.linspace(0, 1, w.size),
                np.sort(w),
                "o-",
                ms=3,
                color=colors[name],
                label=f"{name} (dim {w.size})",
            )
        a.axhline(
            2 / (abs(A) * slope),
            color="k",
            ls=":",
            lw=0.8,
            label="sigma stability edge 2/(|A| phi')",
        )
        a.set_yscale("symlog", linthresh=1e-4)
        a.set(
            xlabel="rank / dim", ylabel="eigenvalue", title="sorted eigenvalues (a middle horizon)"
        )
        a.legend(fontsize=7)
        a = ax[0, 1]
        bins = np.linspace(-5, 2, 36)
        for name in RUNS:
            w = sp[name].ravel()
            a.hist(
                np.log10(np.abs(w[w > 0]) + 1e-300),
                bins,
                histtype="step",
                color=colors[name],
                label=f"{name}: eig > 0",
                density=True,
            )
            a.hist(
                np.log10(np.abs(w[w < 0]) + 1e-300),
                bins,
                histtype="step",
                ls="--",
                color=colors[name],
                label=f"{name}: eig < 0",
                density=True,
            )
        a.axvline(
            np.log10(1 / (n_it * abs(A) * slope)),
            color="k",
            ls=":",
            lw=0.8,
            label="sigma budget edge",
        )
        a.set(xlabel="log10 |eigenvalue|", ylabel="density", title="all sampled horizons")
        a.legend(fontsize=7)
        a = ax[1, 0]
        for name in (n for n in RUNS if sp[n].shape[0]):
            w = np.abs(sp[name])
            th = ds[name]["horizon_t0"].values[ds[name]["spectrum_horizon"].values]
            a.plot(th, np.log10(w.max(axis=1) / w.min(axis=1)), color=colors[name], label=name)
        a.set(
            xlabel="t [s]",
            ylabel="log10 max|eig|/min|eig|",
            title="spread of the spectrum per horizon",
        )
        a.legend(fontsize=7)
        a = ax[1, 1]
        for name in RUNS:
            g = ds[name]["grad_norm"].values
            g = np.where(g < 0, np.nan, g)
            if g.shape[0]:
                a.semilogy(np.nanmedian(g / g[:, :1], axis=0), color=colors[name], label=name)
        a.set(
            xlabel="inner iteration",
            ylabel="median ||grad Phi|| / ||grad Phi||_0",
            title="reduction of ||grad Phi||",
        )
        a.legend(fontsize=7)
        plotting.save(fig, path)
        return {
            "file": path.name,
            "thesis_figure": None,
            "caption": "Eigenvalues of the Hessian of Phi at the FPI's initial iterates, coupled "
            "(60 variables), the same two oscillators with the coupling off (60) and the single "
            "van der Pol (30): sorted at a middle horizon, histograms by sign over the sampled "
            "horizons, the spread per horizon, and the median fall of ||grad Phi|| in the inner "
            "iterations.",
        }


EXPERIMENT = CoupledVdpRhc()
