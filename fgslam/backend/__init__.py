"""Factor-graph backends.

The round model (:mod:`fgslam.backend.solve`: ``solve_batch``, ``solve_isam2``)
works on per-round arrival times; the pairwise model
(:mod:`fgslam.backend.pairwise`) on range differences (``tdoa.csv``).
:mod:`fgslam.backend.synthetic` makes arrival datasets with known truth.
"""
