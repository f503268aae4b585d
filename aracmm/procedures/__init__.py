"""What the machine does: the measuring procedures, one module each.

- :mod:`~aracmm.procedures.cycle`: the probe cycle (search, back off, measure; repeats, spread,
  retries), used by every procedure;
- :mod:`~aracmm.procedures.scan`: the grid scan (executor, resume, report, dry run), with its
  journal and outputs in :mod:`~aracmm.procedures.scan_files`;
- :mod:`~aracmm.procedures.probe_point`: one point, repeated;
- :mod:`~aracmm.procedures.artefacts`: touching reference spheres (pattern, locate, find);
- :mod:`~aracmm.procedures.sphere`, :mod:`~aracmm.procedures.point`,
  :mod:`~aracmm.procedures.volumetric`: the ASME B89.4.22 tests;
- :mod:`~aracmm.procedures.qualify`: the probe's qualification;
- :mod:`~aracmm.procedures.align`: datum alignment, the part frame (``aracmm align``).

Each test is ``run_*(machine, settings) -> result``: ``machine`` an
:class:`aracmm.machine.Machine`, ``settings`` a frozen dataclass (units in the field names),
``result`` a frozen dataclass whose ``to_dict()`` is what ``--json`` prints. ``check_*(settings)``
does a procedure's checks (reachability, routes, clearances) without a machine, so the command
line reports bad input before it opens a port; ``run_*`` checks again before any motion. The
scan is a job (``new_job`` / ``resume_job``, ``check_job``, ``run_job``, ``write_results``)
around the executor ``run_scan(machine, settings, journal, tip_radius)``.
Progress goes to callbacks; the procedures never print, and never import :mod:`aracmm.link`.
"""
