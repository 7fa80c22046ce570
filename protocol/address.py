"""What an address is, for the sockets (:mod:`.transport`) and the pure session machines
alike: one alias, so the I/O edge and the sans-I/O code name the same type."""

#: A UDP peer as the socket reports it: (IPv4 address, port).
Address = tuple[str, int]
