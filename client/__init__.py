"""Thin clients (issue #7): the other place, beside the server, that does I/O."""
