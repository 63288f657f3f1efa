"""sdo: Structured Dynamics Optimization, reproducible end to end."""

__version__ = "0.1.0"
