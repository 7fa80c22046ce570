"""dve: a distributed virtual environment speaking DIS 7 over UDP multicast."""

__version__ = "0.1.0"
