"""Names of the extra arguments of generated functions, shared by the compiler and the solver.

Kept apart from the SymPy-using modules so the solver can run on cached code without SymPy.
"""

BOUND = "bound"  # the bound value of a limited variable (suffixed _<i> per limit)
DT = "dt"  # the time step
LAM = "lam"  # the co-state of the charge-sustaining objective (of its first sustained store)


def lam_name(j: int) -> str:
    """The co-state of the j-th sustained store: ``lam``, ``lam_1``, ``lam_2``…"""
    return LAM if j == 0 else f"{LAM}_{j}"
