"""Packs: the I/O contract of each pack kind (:mod:`.io`), the manifest schema, integrity checks,
signatures and the Triton layout.

Torch-free: the vehicle runtime imports this, and so does ``stamp verify``.
"""
