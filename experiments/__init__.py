"""EVLoc experiments: the synthetic benchmark, its training chain and ablations, benchmarks, diagnostics."""
