"""Rigid-body physics: the world table, collision, the contact solver, sleeping, the step."""
