"""The per-shape maths, no plug-in wiring: tangent planes, spectral and sparse Poisson, DPSR,
the neural SDF decoder."""
