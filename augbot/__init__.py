"""augbot: indoor location for robots and tagged assets from UWB ranges and inertial sensors."""

__version__ = "0.1.0"
