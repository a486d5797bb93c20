"""A loopback radio mesh for tests and the demo: per-link latency, jitter, loss, bursts, rate caps.

* :mod:`lifcore.link_model` -- the pure, seeded per-link model (what happens to one packet).
* :mod:`sim_link.radio.emulator` -- the UDP mesh: one emulator port per node, a scheduler heap.

A real swarm uses a real MAVLink router (mavlink-router: full mesh, signed frames passed
through untouched); ``mavlink-router.conf.example`` is a starting configuration.
"""
