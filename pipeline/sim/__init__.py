"""Simulators: one protocol (:mod:`pipeline.sim.base`), two backends (``mesh`` embedded, ``habitat``)."""
