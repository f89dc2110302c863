"""The RSU-SF release (paper Sec. IV-A): its directory layout, its pickled ``.npy`` samples read
by a restricted unpickler, and the resumable conversion of a released tree into shards.

Imports only the shared modules of :mod:`fedrsu.data`, never ``sim`` or ``training``.
"""
