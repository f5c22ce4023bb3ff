"""hessdsl: a DSL and solver for hybrid energy storage systems of electric vehicles.

Public API (what the CLI, the TUI and the recordings use)::

    import hessdsl
    study = hessdsl.load("models/paper_study.hess")      # parse, check, compile (cached)
    results = study.run(objective="energy", keep_traces=True)
    for pair in results.pairs():
        best = results.optimum(pair)                       # a Point
        traces = results.trace(best)                       # dict of arrays over the cycle
    for point in study.points(chunk=20):                   # streaming, point by point
        ...
"""

__version__ = "0.1.0"


def load(path, lib_paths=(), objective=None, gamma=None, study_name=None, overrides=None):
    """Load a study file; see :func:`hessdsl.solve.study.load`."""
    # the solver (numba, SciPy) loads here, not whenever a hessdsl module is imported
    from hessdsl.solve.study import load as _load

    return _load(path, lib_paths, objective, gamma, study_name, overrides)
