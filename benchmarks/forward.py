"""Forward model: steady_state vs simulate (the paper's approach), gradient cost, flow field.

    python benchmarks/forward.py [--n-segments 80] [--repeat 20] [--baseline-periods 0.02]
                                 [--compare OTHER_TREE] [--rounds 2] [--compare-only]
                                 [--profile]

The paper's filament 0 (L = 72.4 um, a = 2.13 um, A = 2.7e-21 J m, M = 3.3e-8 A m,
mu0 H = 3.44 mT, eta = 1e-3 Pa s, h = 11.6 um) at f = 3 Hz:

- ``steady_state`` (Newton in the co-rotating frame): compile time, warm time, interleaved with
  the previous solver (optimistix Newton, forward-mode autodiff Jacobian, straight-rod start;
  the same residual) and their difference;
- ``simulate`` over 10 field periods from straight, default tolerances (lab frame, Kvaerno5, PID,
  the inextensible projection): compile time, warm time, steps; and the ratio of the two;
- the lead's first ``simulate`` configuration (one Jacobian per step by forward-mode autodiff,
  Newton root finder with the position tolerances, rtol 1e-8 / atol 1e-10) over a short horizon,
  against the current one over the same horizon, and extrapolated to 10 periods;
- a field-based loss, mean |velocity_field(steady_state(h, A, M)) - target|^2 on a 37 x 37 grid,
  against its gradient w.r.t. (log h, log A, log M) (ratio);
- ``velocity_field`` on the 37 x 37 grid in the plane z = h: warm time of the default near/far
  evaluation against every segment in closed form (``exact=True``), with their difference.

``--compare OTHER_TREE`` (e.g. a checkout of main) then measures the warm figures of issue 16
item 4 (``steady_state``, ``velocity_field``, the field loss, its gradient and the forward-mode
Jacobian of the field residual in the 3 parameters, an LM step's) for this tree and the other one
in child processes, alternating, and prints them side by side (``--compare-only``: nothing
else).

Wall-clock times on this machine (named in the output), medians over ``--repeat`` calls (the flow
field and the loss: interleaved with their peer, medians and minima); no
assertions. Other processes on a shared machine inflate the absolute times.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import diffrax  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import jaxfil  # noqa: E402
import jaxfil._quadrature as quadrature  # noqa: E402
from _common import machine  # noqa: E402
from jaxfil._dynamics import _field_direction, _projected_velocity  # noqa: E402
from jaxfil._model import model_scales  # noqa: E402

L, RADIUS, BENDING, MAGNETIZATION = 72.4e-6, 2.13e-6, 2.7e-21, 3.3e-8
FIELD, VISCOSITY, HEIGHT, FREQUENCY = 3.44e-3, 1e-3, 11.6e-6, 3.0


def timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, out


def warm_time(fn, *args, repeat):
    times = [timed(fn, *args)[0] for _ in range(repeat)]
    return float(np.median(times))


def interleaved(calls, repeat):
    """Median and minimum warm times of several (fn, args) calls, timed in alternation so that
    a change in the machine's load affects each alike."""
    times = [[] for _ in calls]
    for _ in range(repeat):
        for t, (fn, args) in zip(times, calls):
            t.append(timed(fn, *args)[0])
    return [(float(np.median(t)), float(np.min(t))) for t in times]


def grid_points():
    """The 37 x 37 field points in the plane z = h, over [-L, L]^2 (m)."""
    g = np.linspace(-L, L, 37)
    gx, gy = np.meshgrid(g, g)
    return jnp.asarray(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, HEIGHT)], -1))


def field_residual(fil, points):
    """velocity_field(steady_state(h, A, M)) - target (m/s, (P, 3)) as a function of (log h,
    log A, log M), the target from A 1.2x and h 1.1x the true values; and the true log
    parameters. Its ``jax.jacfwd`` (3 tangents) is what a Levenberg-Marquardt step of a fit
    computes."""
    target = jaxfil.velocity_field(
        jaxfil.steady_state(fil.replace(bending_modulus=1.2 * BENDING), FIELD, FREQUENCY,
                            1.1 * HEIGHT, VISCOSITY), points)

    def residual(log_params):
        height, bending, magnetization = jnp.exp(log_params)
        f = fil.replace(bending_modulus=bending, magnetization=magnetization)
        state = jaxfil.steady_state(f, FIELD, FREQUENCY, height, VISCOSITY)
        return jaxfil.velocity_field(state, points) - target

    return residual, jnp.log(jnp.array([HEIGHT, BENDING, MAGNETIZATION]))


def field_loss(fil, points):
    """mean |velocity_field(steady_state(h, A, M)) - target|^2 of :func:`field_residual`, as a
    function of (log h, log A, log M); and the true log parameters."""
    residual, p = field_residual(fil, points)
    return (lambda log_params: jnp.mean(jnp.sum(residual(log_params) ** 2, -1))), p


def core_figures(n, repeat):
    """The warm figures of issue 16 item 4 (ms, median and minimum): ``steady_state``,
    ``velocity_field`` 37 x 37, the field loss, its gradient and the forward-mode Jacobian of
    the field residual in the 3 parameters (an LM step's); for ``--compare``."""
    fil = jaxfil.Filament(L, RADIUS, BENDING, MAGNETIZATION, n_segments=n)
    steady = lambda: jaxfil.steady_state(fil, FIELD, FREQUENCY, HEIGHT, VISCOSITY)  # noqa: E731
    st = steady()
    points = grid_points()
    field_fn = jax.jit(jaxfil.velocity_field)
    loss, p = field_loss(fil, points)
    loss_jit, grad_jit = jax.jit(loss), jax.jit(jax.grad(loss))
    jacfwd_jit = jax.jit(jax.jacfwd(field_residual(fil, points)[0]))
    calls = [(steady, ()), (field_fn, (st, points)), (loss_jit, (p,)), (grad_jit, (p,)),
             (jacfwd_jit, (p,))]
    for fn, a in calls:
        timed(fn, *a)
    names = ("steady_state", "velocity_field", "loss", "gradient", "jacfwd")
    out = {name: [1e3 * t for t in times]
           for name, times in zip(names, interleaved(calls, repeat))}
    out["newton_steps"] = int(st.n_steps)
    return out


def compare_trees(other, n, repeat, rounds):
    """:func:`core_figures` of this tree and ``other`` in child processes, alternating, ``rounds``
    times each; prints the side-by-side table (medians over rounds of each child's median)."""
    import json
    import subprocess
    import sys

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    trees = {"this tree": here, "other tree": os.path.abspath(other)}
    runs = {name: [] for name in trees}
    for _ in range(rounds):
        for name, root in trees.items():
            env = dict(os.environ, PYTHONPATH=root)
            out = subprocess.run([sys.executable, os.path.abspath(__file__), "--core-json",
                                  "--n-segments", str(n), "--repeat", str(repeat)], env=env,
                                 check=True, capture_output=True, text=True).stdout
            runs[name].append(json.loads(out.strip().splitlines()[-1]))
    print(f"\n--compare (child processes, {rounds} rounds alternating; medians over the rounds "
          f"of each child's median, minimum over all): this = {here}, other = {other}")
    print(f"  {'warm, ms: median (minimum)':<28s} {'this tree':>16s} {'other tree':>16s} "
          f"{'other / this: medians, minima':>30s}")
    low = {}
    for key in ("steady_state", "velocity_field", "loss", "gradient", "jacfwd"):
        med = {k: float(np.median([r[key][0] for r in v])) for k, v in runs.items()}
        low[key] = {k: min(r[key][1] for r in v) for k, v in runs.items()}
        print(f"  {key:<28s} {med['this tree']:>8.2f} ({low[key]['this tree']:5.2f}) "
              f"{med['other tree']:>8.2f} ({low[key]['other tree']:5.2f}) "
              f"{med['other tree'] / med['this tree']:>18.2f}x "
              f"{low[key]['other tree'] / low[key]['this tree']:>8.2f}x")
    for k, v in runs.items():
        ratio = np.median([r["gradient"][0] / r["loss"][0] for r in v])
        minima = low["gradient"][k] / low["loss"][k]
        jac = np.median([r["jacfwd"][0] / r["loss"][0] for r in v])
        print(f"  gradient / loss, {k}: {ratio:.2f}x (minima {minima:.2f}x); jacfwd / loss "
              f"{jac:.2f}x; Newton steps {v[0]['newton_steps']}")


def flow_profile(fil, repeat):
    """Where ``velocity_field`` on the 37 x 37 grid spends its time: point-segment pairs and
    kernel evaluations per rule, XLA's flop count per far-field evaluation, and the CPU and wall
    time of its parts (compiled separately, timed in alternation), forward and reverse mode."""
    from jaxfil import _flow
    from jaxfil._quadrature import TILE, _tile_sum, gauss_sources, point_force_sum

    st = jaxfil.steady_state(fil, FIELD, FREQUENCY, HEIGHT, VISCOSITY)
    points = grid_points()
    nodes, force = st.nodes, st.force_density
    n_seg, n_pts = nodes.shape[0] - 1, points.shape[0]
    ell = float(jnp.max(jnp.linalg.norm(jnp.diff(nodes, axis=0), axis=-1)))
    closest = _flow.uses_closed_form_near(RADIUS, L, n_seg)
    dist, nearest, _ = jax.jit(_flow._nearest_on_centre_line)(points, nodes)
    n_tiles = -(-n_pts // TILE)
    padded = np.concatenate([np.asarray(dist), np.full(n_tiles * TILE - n_pts, float(dist[0]))])
    active = int(np.sum(np.any(padded.reshape(n_tiles, TILE) < _flow._BLEND_END * ell, axis=1)))
    width = 2 * _flow._HALF_WINDOW + 1
    far_evals = n_tiles * TILE * n_seg * _flow._FAR_ORDER
    near_evals = active * TILE * width * (_flow._NEAR_ORDER + _flow._FAR_ORDER)
    mid = 0.5 * (np.asarray(nodes[1:]) + np.asarray(nodes[:-1]))
    d_pair = np.linalg.norm(np.asarray(points)[:, None] - mid[None], axis=-1) / ell
    print(f"\nflow profile: {n_pts} points, N = {n_seg} (l = {ell * 1e6:.3f} um, radius "
          f"{RADIUS / ell:.2f} l): nearest segments by "
          f"{'closed form' if closest else f'order {_flow._NEAR_ORDER}'}")
    near_pts = [float(np.mean(np.asarray(dist) < r * ell)) for r in (4, 12, 40)]
    print("  pairs with the segment's midpoint within 4 / 12 / 40 l: "
          + " / ".join(f"{np.mean(d_pair < r):.4f}" for r in (4, 12, 40))
          + "; points within 4 / 12 / 40 l of the centre line: "
          + " / ".join(f"{v:.3f}" for v in near_pts))
    print(f"  kernel evaluations: far order {_flow._FAR_ORDER} {far_evals} ({n_tiles} tiles x "
          f"{TILE} x {n_seg} x {_flow._FAR_ORDER}); near window {near_evals} ({active} of "
          f"{n_tiles} tiles x {TILE} x {width} segments x orders {_flow._NEAR_ORDER} + "
          f"{_flow._FAR_ORDER}); closed form {3 * n_pts * closest} segment integrals")

    h, eps = nodes[0, 2], 0.5 * RADIUS**2
    pos, frc = gauss_sources(nodes[:-1], nodes[1:], force[:-1], force[1:], _flow._FAR_ORDER)

    def far(nodes, force, h):
        pos, frc = gauss_sources(nodes[:-1], nodes[1:], force[:-1], force[1:], _flow._FAR_ORDER)
        return point_force_sum(points, h, eps, 1.0, pos[..., :2].reshape(-1, 2),
                               frc[..., :2].reshape(-1, 2))

    def whole(nodes, force, h):
        return _flow._near_far(points, nearest, dist, nodes.at[:, 2].set(h)[:-1],
                               nodes.at[:, 2].set(h)[1:], force[:-1], force[1:], eps, 1.0,
                               RADIUS, closest)

    weights = jnp.asarray(np.random.default_rng(0).normal(size=(n_pts, 3)))
    parts = {
        "velocity_field": (jax.jit(lambda s: jaxfil.velocity_field(s, points)), (st,)),
        "nearest segment search": (jax.jit(lambda n: _flow._nearest_on_centre_line(points, n)),
                                   (nodes,)),
        "far sum alone": (jax.jit(far), (nodes, force, h)),
        "near/far sum": (jax.jit(whole), (nodes, force, h)),
        "far sum: reverse (nodes, f, h)": (jax.jit(jax.grad(
            lambda *a: jnp.sum(far(*a) * weights), argnums=(0, 1, 2))), (nodes, force, h)),
        "near/far sum: reverse": (jax.jit(jax.grad(
            lambda *a: jnp.sum(whole(*a) * weights), argnums=(0, 1, 2))), (nodes, force, h)),
    }
    # XLA's cost analysis skips loop bodies: one tile's sum outside the map of tiles.
    src, frc_tile = pos[..., :2].reshape(1, -1, 2), frc[..., :2].reshape(1, -1, 2)
    cost = jax.jit(lambda p: _tile_sum(p, h, eps, 1.0, src, frc_tile)).lower(
        points[:TILE]).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    per_tile = TILE * src.shape[1]
    print(f"  XLA's cost analysis of one tile's far sum: {cost.get('flops', np.nan) / per_tile:.1f}"
          f" flops and {cost.get('transcendentals', np.nan) / per_tile:.2f} transcendentals "
          "(rsqrt) per evaluation")
    times = {name: ([], []) for name in parts}
    for fn, a in parts.values():
        jax.block_until_ready(fn(*a))
    for _ in range(repeat):
        for name, (fn, a) in parts.items():
            c0, t0 = time.process_time(), time.perf_counter()
            jax.block_until_ready(fn(*a))
            times[name][0].append(time.perf_counter() - t0)
            times[name][1].append(time.process_time() - c0)
    print(f"  {'part (ms)':<32s} {'wall median (min)':>18s} {'CPU median (min)':>18s} "
          f"{'CPU / wall':>10s} {'CPU ns / far evaluation':>24s}   load {os.getloadavg()[0]:.1f}")
    for name, (wall, cpu) in times.items():
        print(f"  {name:<32s} {np.median(wall) * 1e3:9.3f} ({np.min(wall) * 1e3:6.3f}) "
              f"{np.median(cpu) * 1e3:9.3f} ({np.min(cpu) * 1e3:6.3f}) "
              f"{np.median(np.asarray(cpu) / np.asarray(wall)):>10.2f} "
              f"{np.min(cpu) / far_evals * 1e9:>18.2f}")


def optimistix_steady(fil):
    """The previous ``steady_state`` core: optimistix's Newton on the same residual, Jacobian by
    forward-mode autodiff (82 JVPs at N = 80), from a straight rod at the rigid-rod phase lag."""
    from jaxfil._model import rigid_step_out_frequency
    from jaxfil._steady import _residual, _straight_guess

    n = fil.n_segments

    @jax.jit
    def solve(fil, frequency):
        sc = model_scales(fil, FIELD, HEIGHT, VISCOSITY)
        f_c = rigid_step_out_frequency(fil, FIELD, sc.zeta_perp)
        q0 = _straight_guess(n, -jnp.arcsin(jnp.clip(frequency / f_c, -0.9, 0.9)))
        args = (sc.cm, 2 * jnp.pi * frequency * sc.time, sc.ratio)
        sol = optx.root_find(_residual, optx.Newton(rtol=1e-11, atol=1e-11), q0, args,
                             max_steps=64, throw=False)
        return sol.value, sol.stats["num_steps"]

    return solve


def original_simulate(fil, t1, max_steps):
    """The first version of ``simulate`` (before this benchmark): per-step Jacobian by autodiff,
    optimistix Newton with the controller's position tolerances, no drift correction."""
    sc = model_scales(fil, FIELD, HEIGHT, VISCOSITY)
    n = fil.n_segments
    ds = 1.0 / n
    omega = 2 * np.pi * FREQUENCY * sc.time

    def vector_field(t, x, args):
        cm, om, ratio = args
        return _projected_velocity(x, (cm * _field_direction(t, om, 2), ratio, 0.0))[0]

    x0 = jnp.stack([jnp.linspace(-0.5, 0.5, n + 1), jnp.zeros(n + 1)], -1)
    solver = diffrax.Kvaerno5(root_finder=diffrax.with_stepsize_controller_tols(optx.Newton)())

    @jax.jit
    def run(x0):
        return diffrax.diffeqsolve(
            diffrax.ODETerm(vector_field), solver, 0.0, t1 / sc.time, 1e-3 * ds**4, x0,
            args=(sc.cm, omega, sc.ratio),
            stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10, pcoeff=0.3,
                                                      icoeff=0.4),
            max_steps=max_steps, throw=False)

    return run, x0


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n-segments", type=int, default=80)
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--baseline-periods", type=float, default=0.02,
                        help="horizon (field periods) of the original simulate; 0 to skip")
    parser.add_argument("--compare", metavar="OTHER_TREE",
                        help="also run the warm figures of item 4 with another source tree "
                        "(child processes, alternating with this tree)")
    parser.add_argument("--rounds", type=int, default=2, help="--compare rounds")
    parser.add_argument("--compare-only", action="store_true",
                        help="with --compare: only the side-by-side figures")
    parser.add_argument("--profile", action="store_true",
                        help="only the flow's profile: pairs per rule, time of its parts")
    parser.add_argument("--core-json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    n = args.n_segments
    if args.core_json:
        import json
        print(json.dumps(core_figures(n, args.repeat)))
        return
    rows = []

    def row(name, value, unit, note=""):
        rows.append((name, value, unit, note))
        print(f"  {name:<52s} {value:>12.4g} {unit:<4s} {note}", flush=True)

    print(f"machine: {machine(jax=jax.__version__, diffrax=diffrax.__version__)}")
    print(f"filament 0 at {FREQUENCY} Hz, N = {n} segments")
    if args.profile:
        flow_profile(jaxfil.Filament(L, RADIUS, BENDING, MAGNETIZATION, n_segments=n),
                     5 * args.repeat)
        return
    if args.compare and args.compare_only:
        compare_trees(args.compare, n, args.repeat, args.rounds)
        return
    jnp.zeros(1).block_until_ready()
    fil = jaxfil.Filament(L, RADIUS, BENDING, MAGNETIZATION, n_segments=n)

    # --- steady state vs simulate ---------------------------------------------------------
    def steady():
        return jaxfil.steady_state(fil, FIELD, FREQUENCY, HEIGHT, VISCOSITY)

    t_first, st = timed(steady)
    previous = optimistix_steady(fil)
    frequency = jnp.asarray(FREQUENCY)
    t_first_previous, (q_previous, steps_previous) = timed(previous, fil, frequency)
    (t_steady, min_steady), (t_previous, min_previous) = interleaved(
        [(steady, ()), (previous, (fil, frequency))], repeat=args.repeat)
    row("steady_state: first call (compile + run)", t_first, "s")
    row("steady_state: warm", t_steady * 1e3, "ms",
        f"({int(st.n_steps)} Newton steps; minimum {min_steady * 1e3:.2f}; target <= 2)")
    d = np.diff(np.asarray(st.nodes[:, :2]), axis=0)
    theta = np.arctan2(d[:, 1], d[:, 0]) - float(st.phase_lag)
    row("previous solver (optimistix, autodiff Jacobian): warm", t_previous * 1e3, "ms",
        f"({int(steps_previous)} Newton steps; minimum {min_previous * 1e3:.2f}; first call "
        f"{t_first_previous:.1f} s)")
    row("ratio previous / steady_state", t_previous / t_steady, "x",
        f"(ratio of the minima {min_previous / min_steady:.2f}; max angle difference "
        f"{np.abs(theta - np.asarray(q_previous[:n])).max():.1e} rad)")

    t1 = 10 / FREQUENCY
    def simulate(t1=t1):
        return jaxfil.simulate(fil, FIELD, FREQUENCY, HEIGHT, VISCOSITY, t1=t1, n_save=11)

    t_first_sim, sol = timed(simulate)
    t_sim = warm_time(simulate, repeat=max(1, min(3, args.repeat)))
    steps = int(sol.stats["num_steps"])
    row("simulate 10 periods: first call (compile + run)", t_first_sim, "s")
    row("simulate 10 periods: compile (first - warm)", t_first_sim - t_sim, "s")
    row("simulate 10 periods: warm", t_sim, "s",
        f"({steps} steps, {int(sol.stats['num_rejected_steps'])} rejected, "
        f"{t_sim / steps * 1e3:.2f} ms/step)")
    row("ratio simulate(10 periods) / steady_state", t_sim / t_steady, "x", "(target >= 100)")
    phi, omega = float(st.phase_lag), 2 * np.pi * FREQUENCY
    angle = omega * float(sol.ts[-1]) - phi
    c, s = np.cos(-angle), np.sin(-angle)
    x = np.asarray(sol.nodes[-1])
    x = np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1]], -1)
    row("simulate vs steady_state after 10 periods |dx|/L", np.abs(x - st.nodes[:, :2]).max() / L,
        "")
    seg = np.linalg.norm(np.diff(np.asarray(sol.nodes), axis=1), axis=-1).sum(-1)
    row("simulate: relative length drift over 10 periods", np.abs(seg / L - 1).max(), "")

    # --- the original simulate, short horizon ----------------------------------------------
    if args.baseline_periods > 0:
        horizon = args.baseline_periods / FREQUENCY
        run, x0 = original_simulate(fil, horizon, max_steps=100_000)
        t_first_orig, out = timed(run, x0)
        t_orig = timed(run, x0)[0]
        timed(simulate, horizon)
        t_new = warm_time(simulate, horizon, repeat=3)
        steps_orig = int(out.stats["num_steps"])
        row(f"original simulate, {args.baseline_periods:g} periods: warm", t_orig, "s",
            f"({steps_orig} steps, {int(out.stats['num_rejected_steps'])} rejected, "
            f"{t_orig / steps_orig * 1e3:.1f} ms/step)")
        row(f"current simulate, {args.baseline_periods:g} periods: warm", t_new, "s")
        row("ratio original / current, same horizon", t_orig / t_new, "x")
        row("original simulate, extrapolated to 10 periods", t_orig * 10 / args.baseline_periods,
            "s", "(linear in time; the first periods are the transient)")

    # --- flow field, loss and gradient ------------------------------------------------------
    points = grid_points()
    field_fn = jax.jit(jaxfil.velocity_field)
    t_first_field, u = timed(field_fn, st, points)
    exact_fn = jax.jit(lambda s, p: jaxfil.velocity_field(s, p, exact=True))
    t_first_exact, u_exact = timed(exact_fn, st, points)
    # The same near/far evaluation with one plain sum per velocity component instead of the fused
    # variadic reduction (jaxfil._quadrature._sum_sources), traced while it is swapped in.
    unfused_fn = jax.jit(lambda s, p: jaxfil.velocity_field(s, p))
    fused_sum = quadrature._sum_sources
    quadrature._sum_sources = lambda *u: tuple(jnp.sum(c, axis=-1) for c in u)
    try:
        u_unfused = unfused_fn(st, points)
    finally:
        quadrature._sum_sources = fused_sum
    (t_field, min_field), (t_exact, min_exact), (t_unfused, min_unfused) = interleaved(
        [(field_fn, (st, points)), (exact_fn, (st, points)), (unfused_fn, (st, points))],
        repeat=5 * args.repeat)
    row("velocity_field 37x37: first call", t_first_field, "s")
    row("velocity_field 37x37: warm", t_field * 1e3, "ms",
        f"(target <= 1.5; minimum {min_field * 1e3:.2f})")
    row("velocity_field 37x37, every segment closed form: warm", t_exact * 1e3, "ms",
        f"(first call {t_first_exact:.1f} s; minimum {min_exact * 1e3:.2f})")
    row("ratio closed form / near-far", t_exact / t_field, "x",
        f"(max difference {float(jnp.abs(u - u_exact).max() / jnp.abs(u_exact).max()):.1e} "
        "of the field)")
    row("velocity_field 37x37, plain sums, not fused: warm", t_unfused * 1e3, "ms",
        f"(minimum {min_unfused * 1e3:.2f}; max difference "
        f"{float(jnp.abs(u - u_unfused).max() / jnp.abs(u).max()):.1e})")
    row("ratio unfused / fused", t_unfused / t_field, "x")

    loss, p = field_loss(fil, points)
    loss_jit, grad_jit = jax.jit(loss), jax.jit(jax.grad(loss))
    t_first_loss, _ = timed(loss_jit, p)
    t_first_grad, _ = timed(grad_jit, p)
    (t_loss, min_loss), (t_grad, min_grad) = interleaved(
        [(loss_jit, (p,)), (grad_jit, (p,))], repeat=2 * args.repeat)
    row("field loss: first call", t_first_loss, "s")
    row("field loss gradient (h, A, M): first call", t_first_grad, "s")
    row("field loss: warm", t_loss * 1e3, "ms")
    row("field loss gradient (h, A, M): warm", t_grad * 1e3, "ms")
    row("ratio gradient / loss", t_grad / t_loss, "x",
        f"(target <= 2.5; ratio of the minima {min_grad / min_loss:.2f})")
    print(f"JAX backend: {jax.default_backend()} ({jax.devices()[0].device_kind})")
    if args.compare:
        compare_trees(args.compare, n, args.repeat, args.rounds)


if __name__ == "__main__":
    main()
