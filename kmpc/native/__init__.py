"""The C that kmpc compiles, in one place: ``rk45.c`` (the true plant's integrator, :mod:`kmpc.plant`), ``mlp.c`` (the
MLP kernels of the compiled NMPC, :mod:`kmpc.nmpc.codegen`) and the gcc build of every library
(:mod:`kmpc.native.build`)."""
