"""The harness's dynamics models: :mod:`cartan.nn` under the names the harness has always used.

``BaselineModel`` is :class:`cartan.nn.PlainDynamics`, ``SymmetricModel`` is
:class:`cartan.nn.EquivariantDynamics` (its frame: a module, or anything
:func:`cartan.load_frame` accepts), ``DynamicsModel`` is :class:`cartan.nn.Dynamics`.
"""

from cartan.nn import MLP, count_parameters, equivariance_error, sample_group
from cartan.nn import Dynamics as DynamicsModel
from cartan.nn import EquivariantDynamics as SymmetricModel
from cartan.nn import PlainDynamics as BaselineModel

__all__ = [
    "MLP",
    "DynamicsModel",
    "BaselineModel",
    "SymmetricModel",
    "sample_group",
    "equivariance_error",
    "count_parameters",
]
