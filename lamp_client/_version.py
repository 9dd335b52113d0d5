"""The client's version: in step with the service's API (``lamp`` 0.2.0 = answer shape 2)."""

__version__ = "0.2.0"
