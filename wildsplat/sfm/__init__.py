"""Camera solvers that produce a sparse ``Reconstruction`` from images."""
