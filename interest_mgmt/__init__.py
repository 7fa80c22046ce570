"""dve.interest_mgmt package."""
