"""The wire protocol: DIS 7 PDUs and dve's extension PDUs, sans-I/O (``transport`` aside).

``codec.encode``/``codec.decode`` handle one PDU, ``bundle`` several per datagram,
``batch`` many Entity State PDUs at once from struct-of-arrays.
"""
