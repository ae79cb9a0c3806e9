"""Controllers behind one protocol, looked up by name (``make_controller``)."""

from neuroflock.controllers import dnc as _dnc  # noqa: F401  (registers dnc)
from neuroflock.controllers import mpc as _mpc  # noqa: F401  (registers cmpc, dmpc)
from neuroflock.controllers import reynolds as _reynolds  # noqa: F401  (registers)
from neuroflock.controllers.base import (
    Controller,
    controller_names,
    make_controller,
    register_controller,
)

__all__ = ["Controller", "controller_names", "make_controller", "register_controller"]
