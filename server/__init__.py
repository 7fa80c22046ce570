"""The authoritative server daemon (issue #6): one of the two places that do I/O."""
