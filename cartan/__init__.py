"""cartan: Cartan moving frames for equivariant learned dynamics.

The pipeline reads top to bottom, each layer importing only those before it:

    spec (YAML -> System) -> group (action in solver coordinates, axioms, law)
    -> solver (moving frame, rho, checks) -> codegen (numpy/torch modules) -> harness

Public API::

    d = cartan.derive("specs/car.yaml")     # parse, solve and check; writes nothing
    d.sources()                              # {"car_numpy.py": "...", "car_torch.py": "..."}
    cartan.write(d, "generated")             # write the modules atomically
    car = cartan.load_frame("specs/car.yaml")  # a module satisfying cartan.Frame (derived, cached)

Learned dynamics models on a frame live in ``cartan.nn`` (imports torch; not imported here).
"""

__version__ = "0.1.0"

from .api import Derivation, derive, write  # noqa: E402
from .contract import Frame  # noqa: E402
from .errors import CartanError, SpecError  # noqa: E402
from .loader import load_frame  # noqa: E402

__all__ = ["Derivation", "derive", "write", "load_frame", "Frame", "CartanError", "SpecError",
           "__version__"]
