"""The session protocol's one home, sans-I/O (in the style of h11): pure functions and
state machines that take bytes and times and give back events and bytes, with no socket
and no clock of their own. The server, the replayer's stand-in server, the client and the
test fakes all drive these, so each rule of docs/SESSION_PROTOCOL.md is written once.

- :mod:`.sessions`: the server's session table (Join nonce, pending sessions, time-outs),
  its site ids recycled by :mod:`.id_pool`; :mod:`.client` the client's side (Join until
  Welcome, challenge, AuthTrailer counter, heartbeats, join retries as deadlines).
- :mod:`.receive`: the control port's receive rules (trailer, token, verify, rate limit,
  decode) as one verdict per datagram; :mod:`.auth` the trailer check and token buckets.
- :mod:`.nack`: answering a Nack (merged ranges, budget, one cap, Gone);
  :mod:`.recovery` the receiver's side (gap detection, Nack with back-off).
- :mod:`.late_join`: the late-join snapshot's typed, versioned frames.
- :mod:`.ownership`: who owns an entity after an ownership announce.
- :mod:`.keys`: packed entity keys, vectorised and scalar.
"""
