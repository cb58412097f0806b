"""Example problems for the generic HJB solver (one module per system, as hj_reachability keeps
``systems/``): small, exactly specified test cases that benchmarks and tests share."""
