"""Everything simulated, in three rooms: ``physics`` (the cantilever and its forces,
kernels, steady state, sweeps, studies), ``plant`` (the virtual AFM behind the simulated
instruments) and ``emulators`` (the SCPI servers of ``afm-lab serve-sim``). Physics
imports neither of the others; only the simulated backends, the rig builder and
``serve-sim`` import the plant or the emulators."""
