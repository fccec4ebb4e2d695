"""The mainframe (central PC): Zenoh router, pose sources, coordinator, safety monitor, fleet, recorder.

It never decides for a car (seed §III.B): it tracks poses, assigns queue identities (i, j)
and relays information. See ``mainframe/README.md``.
"""
