"""Benchmark: the thesis's 201-point forward sweep (beta 0.9-1.1, xs 0.4, B 0).

afm_lab (numba RK4, fixed steps per period, state carried) against the same procedure
written plainly with scipy.integrate.solve_ivp (LSODA): one drive period per call, the
state carried, the Appendix B.2 steady-state rule (last 100 periods, same tolerance).
LSODA runs on a few frequency points only, each started from the state afm_lab had
before that point, so amplitudes can be compared point by point; its time for the full
sweep is extrapolated from its time per period and afm_lab's period count.

Prints compile/cache-load time, both sweep times, the ratio and the largest amplitude
difference. Run: .venv/bin/python benchmarks/bench_sweep.py [--points 3]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np


def scipy_point(model, beta, xs_norm, state, tol, window, max_periods, samples_per_period=400):
    """Steady state at one beta with solve_ivp LSODA, one period per call."""
    from scipy.integrate import solve_ivp

    from afm_lab.sim.physics.forces import tip_sample_force_norm

    fp = model.force_params()
    inv_q = 1.0 / model.q
    amp = 1.0 / model.q
    period = 2 * math.pi / beta

    def rhs(t, y):
        x, v = y
        return [v, amp * math.cos(beta * t) - inv_q * v - x + tip_sample_force_norm(x + xs_norm, fp)]

    t_eval = np.linspace(0.0, period, samples_per_period + 1)
    y = np.array(state, dtype=float)
    maxes, mins = [], []
    for n in range(1, max_periods + 1):
        sol = solve_ivp(rhs, (0.0, period), y, method="LSODA", t_eval=t_eval, rtol=1e-9, atol=1e-11)
        x = sol.y[0]
        maxes.append(x.max())
        mins.append(x.min())
        y = sol.y[:, -1]
        if n >= window:
            m = np.asarray(maxes[-window:]) - maxes[-1]
            k = np.asarray(mins[-window:]) - mins[-1]
            if math.sqrt(np.dot(m, m)) < tol and math.sqrt(np.dot(k, k)) < tol:
                break
    return 0.5 * (maxes[-1] - mins[-1]), n


_COMPILE_SNIPPET = """
import time
t0 = time.perf_counter()
from afm_lab.sim.physics import studies
from afm_lab.sim.physics.params import CantileverModel
from afm_lab.sim.physics.steady import IntegrationSettings
t1 = time.perf_counter()
studies.amplitude_sweep(CantileverModel(), [1.0], 0.4, settings=IntegrationSettings(max_periods=100))
print(time.perf_counter() - t1)
"""


def compile_time_s() -> float:
    """First-call time in a fresh process with an empty numba cache (a true compile)."""
    import os
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = subprocess.run([sys.executable, "-c", _COMPILE_SNIPPET], env=env, capture_output=True,
                             text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=3, help="frequency points run with LSODA")
    ap.add_argument("--repeats", type=int, default=3, help="afm_lab sweep repeats (best is reported)")
    args = ap.parse_args()

    t0 = time.perf_counter()
    from afm_lab.sim.physics import kernels
    from afm_lab.sim.physics import studies
    from afm_lab.sim.physics.params import CantileverModel
    from afm_lab.sim.physics.steady import IntegrationSettings

    model = CantileverModel()
    settings = IntegrationSettings()
    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    studies.amplitude_sweep(model, [1.0], 0.4, settings=IntegrationSettings(max_periods=100))
    t_first = time.perf_counter() - t0
    stats = kernels.integrate_to_steady.stats
    print(f"compile (fresh numba cache, separate process): {compile_time_s():.2f} s")
    print(f"this process: import {t_import:.2f} s; first call {t_first:.2f} s "
          f"(numba cache hits={sum(stats.cache_hits.values())} misses={sum(stats.cache_misses.values())})")

    betas = np.round(np.arange(0.9, 1.1 + 1e-9, 0.001), 6)
    best = math.inf
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        sweep = studies.amplitude_sweep(model, betas, 0.4, 0.0, "forward", settings=settings)
        best = min(best, time.perf_counter() - t0)
    print(f"afm_lab: {betas.size}-point sweep {best:.3f} s ({sweep.periods_total} periods, "
          f"{settings.steps_per_period} RK4 steps/period, {best / sweep.periods_total * 1e6:.2f} us/period); "
          f"target < 0.3 s: {'OK' if best < 0.3 else 'MISSED'}")

    # LSODA on a few points spread over the sweep, each from afm_lab's state before it.
    idx = np.unique(np.linspace(0, betas.size - 1, args.points).round().astype(int))
    t_scipy = 0.0
    periods_scipy = 0
    worst = 0.0
    for i in idx:
        if i == 0:
            start = np.zeros(2)
        else:
            start = studies.amplitude_sweep(model, betas[:i], 0.4, settings=settings).final_state
        t0 = time.perf_counter()
        a_sp, n_sp = scipy_point(model, betas[i], 0.4, start, settings.tol, settings.window, settings.max_periods)
        t_scipy += time.perf_counter() - t0
        periods_scipy += n_sp
        diff = abs(a_sp - sweep.amplitude[i])
        worst = max(worst, diff)
        print(f"  beta={betas[i]:.3f}: afm_lab A/A0={sweep.amplitude[i]:.6f} ({sweep.periods[i]} periods)  "
              f"LSODA A/A0={a_sp:.6f} ({n_sp} periods)  |diff|={diff:.2e}")
    per_period = t_scipy / periods_scipy
    est = per_period * sweep.periods_total
    print(f"solve_ivp LSODA: {t_scipy:.2f} s for {periods_scipy} periods ({per_period * 1e3:.2f} ms/period); "
          f"extrapolated full sweep {est:.1f} s")
    print(f"speed-up afm_lab vs LSODA: {est / best:.0f}x (target >= 500x: {'OK' if est / best >= 500 else 'MISSED'})")
    print(f"largest amplitude difference on common points: {worst:.2e} A0 "
          f"(limit 1e-3: {'OK' if worst < 1e-3 else 'MISSED'})")


if __name__ == "__main__":
    main()
