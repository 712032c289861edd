"""The communication contract and plumbing (floor 3).

Keys, wire format, Zenoh session options, mailbox, liveliness handshake, the
node base and the MCAP recorder.
"""
