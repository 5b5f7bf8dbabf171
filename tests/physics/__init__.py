"""Physics tests: exact solutions, conservation laws, the paper's cases, serial vs mpirun
agreement and the demos (a package, so its module names do not clash with tests/unit)."""
