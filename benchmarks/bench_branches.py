"""Benchmark (issue 19): stable-branch sweep by shooting, and the full continuation.

1. The thesis's 201-point forward sweep (beta 0.9-1.1, xs 0.4, B 0) by shooting
   (``method="shooting"``) and by integrating to steady state (``method="integrate"``), in
   the same run; the same procedure with scipy's solve_ivp LSODA (one period per call, the
   Appendix B.2 steady-state rule) on a few points, extrapolated to the sweep from its time
   per period and the integrate method's period count. Target: shooting <= 0.05 s.
2. Continuation through both folds, beta 0.9-1.8 at xs 0.5. Target: < 0.5 s.

Best of ``--repeats`` runs (one process, i.e. one core). Run:
    PYTHONPATH=. .venv/bin/python benchmarks/bench_branches.py [--repeats 5] [--points 3]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np


def lsoda_point(model, beta, xs_norm, state, tol, window, max_periods, samples_per_period=400):
    """Steady state at one beta with solve_ivp LSODA, one period per call; (amplitude, periods)."""
    from scipy.integrate import solve_ivp

    from afm_lab.sim.physics.forces import tip_sample_force_norm

    fp = model.force_params()
    inv_q = 1.0 / model.q
    amp = model.drive_amplitude_norm
    period = 2 * math.pi / beta

    def rhs(t, y):
        return [y[1], amp * math.cos(beta * t) - inv_q * y[1] - y[0] + tip_sample_force_norm(y[0] + xs_norm, fp)]

    t_eval = np.linspace(0.0, period, samples_per_period + 1)
    y = np.array(state, dtype=float)
    maxes, mins = [], []
    n = 0
    for n in range(1, max_periods + 1):
        sol = solve_ivp(rhs, (0.0, period), y, method="LSODA", t_eval=t_eval, rtol=1e-9, atol=1e-11)
        maxes.append(sol.y[0].max())
        mins.append(sol.y[0].min())
        y = sol.y[:, -1]
        if n >= window:
            a = np.asarray(maxes[-window:]) - maxes[-1]
            b = np.asarray(mins[-window:]) - mins[-1]
            if math.sqrt(a @ a) < tol and math.sqrt(b @ b) < tol:
                break
    return 0.5 * (maxes[-1] - mins[-1]), n


def best_of(fn, repeats):
    best, out = math.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="repeats per timing (best is reported)")
    ap.add_argument("--points", type=int, default=3, help="frequency points run with LSODA")
    args = ap.parse_args()

    t0 = time.perf_counter()
    from afm_lab.sim.physics import studies
    from afm_lab.sim.physics.continuation import continue_branch
    from afm_lab.sim.physics.params import CantileverModel
    from afm_lab.sim.physics.steady import IntegrationSettings

    model = CantileverModel()
    settings = IntegrationSettings()
    studies.amplitude_sweep(model, [1.0, 1.001], 0.4, method="shooting")  # compile / load caches
    continue_branch(model, "beta", 0.9, 0.92, xs_norm=0.5)
    print(f"import + first calls (numba compile or cache load): {time.perf_counter() - t0:.2f} s")

    betas = np.round(np.arange(0.9, 1.1 + 1e-9, 0.001), 6)
    t_shoot, shoot = best_of(lambda: studies.amplitude_sweep(model, betas, 0.4, method="shooting"), args.repeats)
    t_int, integ = best_of(lambda: studies.amplitude_sweep(model, betas, 0.4, method="integrate"),
                           max(1, args.repeats // 2))
    diff = float(np.max(np.abs(shoot.amplitude - integ.amplitude)))
    print(f"sweep {betas.size} points, xs 0.4: shooting {t_shoot * 1e3:.1f} ms ({shoot.periods_total} period "
          f"evaluations), integrate {t_int * 1e3:.1f} ms ({integ.periods_total} periods); "
          f"ratio integrate/shooting {t_int / t_shoot:.1f}x; largest amplitude difference {diff:.1e} A0 "
          f"(limit 1e-4: {'OK' if diff < 1e-4 else 'MISSED'})")
    print(f"  target shooting <= 0.05 s: {'OK' if t_shoot <= 0.05 else 'MISSED'}")

    idx = np.unique(np.linspace(0, betas.size - 1, args.points).round().astype(int))
    t_l, periods_l, worst = 0.0, 0, 0.0
    for i in idx:
        start = np.zeros(2) if i == 0 else studies.amplitude_sweep(model, betas[:i], 0.4, method="shooting").final_state
        t0 = time.perf_counter()
        a, n = lsoda_point(model, betas[i], 0.4, start, settings.tol, settings.window, settings.max_periods)
        t_l += time.perf_counter() - t0
        periods_l += n
        worst = max(worst, abs(a - shoot.amplitude[i]))
    est = t_l / periods_l * integ.periods_total
    print(f"solve_ivp LSODA: {t_l / periods_l * 1e3:.2f} ms/period over {periods_l} periods, full sweep "
          f"extrapolated {est:.1f} s; ratio LSODA/shooting {est / t_shoot:.0f}x; largest difference to "
          f"shooting on its points {worst:.1e} A0")

    t_c, br = best_of(lambda: continue_branch(model, "beta", 0.9, 1.8, xs_norm=0.5), args.repeats)
    folds = ", ".join(f"{f.kind} beta={f.beta:.5f}" for f in br.folds)
    print(f"continuation beta 0.9-1.8 at xs 0.5: {t_c * 1e3:.0f} ms, {len(br.values)} points, "
          f"{br.evaluations} period evaluations; folds: {folds}")
    print(f"  target < 0.5 s: {'OK' if t_c < 0.5 else 'MISSED'}")


if __name__ == "__main__":
    main()
