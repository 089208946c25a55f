"""Physics of the virtual AFM: cantilever model, tip-sample forces, fast kernels, studies."""
