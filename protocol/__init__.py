"""dve.protocol package."""
