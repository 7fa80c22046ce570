"""dve.client package."""
