"""The name pyserial looks the ``sim://`` handler up by: ``aracmm.sim.protocol_sim.Serial``.

pyserial imports ``<package>.protocol_<scheme>`` for each package that
:func:`aracmm.sim.port.register` put in ``serial.protocol_handler_packages``; the handler itself
is :class:`aracmm.sim.port.Serial`.
"""

from aracmm.sim.port import Serial

__all__ = ["Serial"]
