"""BOP 2019 evaluation (metrics identical to the BOP toolkit), the `bop` runner and the benchmark.

`metrics`: pure pose error functions (vsd, mssd, mspd, add, adds, re, te) and symmetry
transforms; `render`: depth images for VSD; `ar`: errors, matching, recalls and AR of a results
CSV; `runner`: the estimator over a dataset's targets into a results CSV; `benchmark`: the
report with the paper's tables.
"""
