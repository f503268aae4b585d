"""CAD-driven inspection (issue 19): the probe's collision geometry against a part's mesh
(:mod:`aracmm.inspection.collision`). Pure math: no I/O, no link, no simulator."""
