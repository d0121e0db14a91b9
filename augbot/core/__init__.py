"""The floor every part stands on: the bus, the part base class and the registries' entry type,
the clock, the pacer and the progress line.

It imports no source, estimator, sink or assembly (a test walks the import graph to hold it so):
parts import it, never the other way round. What builds a run out of the parts is
:mod:`augbot.runtime`, one layer up.
"""
