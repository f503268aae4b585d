"""The simulated arm: firmware side of the protocol, a world of meshes, an error model.

:mod:`~aracmm.sim.board` is the simulated board (the firmware in Python) and
:mod:`~aracmm.sim.execution` its segment execution and lookahead, :mod:`~aracmm.sim.homing`
its homing; :mod:`~aracmm.sim.port` puts it behind pyserial as ``sim://`` (call
:func:`aracmm.sim.port.register` first) and :mod:`~aracmm.sim.pty` on a pseudo-terminal;
:mod:`~aracmm.sim.world`, :mod:`~aracmm.sim.contact` and :mod:`~aracmm.sim.physics` are what
the probe can touch, the contact queries and the true arm's error model.
"""
