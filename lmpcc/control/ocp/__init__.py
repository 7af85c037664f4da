"""The MPCC's optimal-control problem in parts, as acados' interface splits it.

- :mod:`.layout` -- dimensions: the stage variables, their scaling and indices in w, the parameter
  vector's layout, pack / unpack (:class:`OCPLayout`);
- :mod:`.dynamics` -- the stage dynamics x_{k+1} = F(x_k, u_k, p_k) with the learned door
  (:class:`StageDynamics`);
- :mod:`.sigma` -- the propagation of the covariance of [v_y, r] as stage states (:class:`SigmaPropagation`);
- :mod:`.stage` -- one stage's constraints, bounds and cost, and its block of the NLP (:class:`MPCCStage`);
- :mod:`.assembly` -- the NLP stacked from the stage blocks (:class:`AssembledNLP`).

:class:`lmpcc.control.mpcc.MPCCFormulation` is their composition.
"""

from lmpcc.control.ocp.assembly import AssembledNLP
from lmpcc.control.ocp.dynamics import PredictionModel, StageDynamics
from lmpcc.control.ocp.layout import INPUT_NAMES, NU, NX, STATE_NAMES, WEIGHT_NAMES, OCPLayout
from lmpcc.control.ocp.sigma import SigmaPropagation
from lmpcc.control.ocp.stage import COST_TERMS, MPCCStage, StageBlock

__all__ = [
    "COST_TERMS",
    "INPUT_NAMES",
    "NU",
    "NX",
    "STATE_NAMES",
    "WEIGHT_NAMES",
    "AssembledNLP",
    "MPCCStage",
    "OCPLayout",
    "PredictionModel",
    "SigmaPropagation",
    "StageBlock",
    "StageDynamics",
]
