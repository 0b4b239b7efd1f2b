"""numpy references of the compiled kernels (``tracking.kernels``): the definitions and the tests' oracles.

One module a production module, named after it (``reference.hand_model`` holds the references
of ``tracking.hand_model``'s compiled functions), each function named after the one it is the
reference of. ``tests/test_kernels.py`` compares every kernel with its reference;
``benchmarks/bench_kernels.py`` times the two. pytest puts ``tests/`` on the path, so the tests
``from reference import hand_model``.

Not here: the references that production code runs too, as a fallback, which stay beside the
function they are the reference of: ``pose_prior.GaussMarkov.transition_numpy`` (a prior is
built without numba; a singular covariance raises as numpy does), ``PoseFilter._update_numpy``
and ``effective_parameters_numpy`` (singular matrices) and ``pose_prior._pose_difference_1``
(one pair of 1-d poses that are not (27,)).
"""
