"""Tracking filters (seed chapter 2): Kalman filters for positions and orientations."""
