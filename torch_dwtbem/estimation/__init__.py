"""Online Poisson's ratio from observed motion (method.md section 7).

Between control steps k and k+1 the observed boundary displacement ``du_k`` and the measured
gripper displacement ``dp_k`` satisfy ``dp_k ~ A_k(nu) du_k`` (or ``s A_k(nu) du_k`` with an
unknown gain ``s`` when ``estimate_scale``: silhouette feedback under-predicts gripper motion,
docs/method.md section 6, adaptive gain). Over a sliding window, per scene::

    nu_hat = argmin_{nu in bounds}  sum_k ||dp_k - s A_k(nu) du_k||^2 / sum_k ||dp_k||^2
                                    + beta (nu - prior)^2

The data term is normalised by the window's ``sum ||dp_k||^2`` so that ``beta`` is
dimensionless (px, mm and m give the same weighting); without a prior this does not change
the minimiser. ``s`` is solved in closed form for every nu (variable projection).

:func:`estimate_nu` is the pure function; :class:`PoissonEstimator` keeps the window, skips
steps with too little motion and writes the estimate into a BEM's learnable nu.

Modules: :mod:`.fit` (:func:`estimate_nu`, :class:`ChebyshevPrediction`, the searches) and
:mod:`.online` (:class:`PoissonEstimator`).
"""

from .fit import ChebyshevPrediction, NuEstimate, estimate_nu
from .online import PoissonEstimator

__all__ = ["ChebyshevPrediction", "NuEstimate", "PoissonEstimator", "estimate_nu"]
