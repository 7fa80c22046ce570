"""dve.server package."""
