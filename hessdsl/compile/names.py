"""Names of the extra arguments of generated functions, shared by the compiler and the solver.

Kept apart from the SymPy-using modules so the solver can run on cached code without SymPy.
"""

BOUND = "bound"  # the bound value of a limited variable (suffixed _<i> per limit)
DT = "dt"  # the time step
LAM = "lam"  # the co-state of the charge-sustaining objective
