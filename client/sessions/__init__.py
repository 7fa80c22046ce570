"""Recorded sessions: ``dve record``, ``dve replay``, ``dve inspect`` and ``dve export``."""
