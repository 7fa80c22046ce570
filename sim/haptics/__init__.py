"""Haptic rendering (seed chapter 4): signed distance fields and the god-object force model."""
