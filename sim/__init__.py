"""dve.sim package."""
