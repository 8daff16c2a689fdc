"""Stage ``depth``: bilateral normal integration (paper eq. 3; Cao et al. 2022) of the front and
back normal maps. Kernels: :mod:`.bini` (the integration), :mod:`.solvers` (linear solvers),
:mod:`.grid` (pixel graph), :mod:`.views` (the back map), :mod:`.reference` (slow reference)."""
from .bini import OFFSET_RULE, BilateralIntegrator, IntegrationResult, bilateral_integration, prepare_normals
from .solvers import DEFAULT_SOLVER, SOLVERS, make_solver
from .views import back_view, from_back_view, integrate_back

__all__ = ["OFFSET_RULE", "BilateralIntegrator", "IntegrationResult", "bilateral_integration", "prepare_normals",
           "DEFAULT_SOLVER", "SOLVERS", "make_solver", "back_view", "from_back_view", "integrate_back"]
