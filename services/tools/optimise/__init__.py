"""The dosing optimiser (issue 14): the least grease that keeps every curve where it should be.

``optimise(problem, jobs=, progress=, cancel=)`` searches every lubricator's settings over a
horizon's traffic through the what-if engine (``services.tools.whatif``: the one handler on
copies of the state) and returns ``schemas.optimise.OptimiseResult``. The search:
``services.tools.optimise.search``; docs/model.md "The dosing optimiser".
"""

from services.tools.optimise.problem import OptimiseCancelled, OptimiseError, OptimiseProblem
from services.tools.optimise.search import optimise

__all__ = ["OptimiseCancelled", "OptimiseError", "OptimiseProblem", "optimise"]
