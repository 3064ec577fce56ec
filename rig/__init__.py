"""Light-field capture rig: core types, geometry, device protocols, configuration, errors, and hardware drivers."""

__version__ = "0.1.0"
