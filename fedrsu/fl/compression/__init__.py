"""``fl.compression``: compressed client updates (and optionally downloads) whose encoded bytes are what
crosses the wire and what the simulated clock charges.

- :mod:`.codec`: the contract (:class:`Codec`, :class:`Encoded` with its exact ``nbytes``, :class:`Chain`);
- :mod:`.floats`: ``fp16``, ``bf16``; further codecs (``int8``, ``topk``, ``qsgd``) each in their own module;
- :mod:`.registry`: the config's codec names and :func:`parse_chain`.
"""
from fedrsu.fl.compression.codec import Chain, Codec, Encoded
from fedrsu.fl.compression.registry import CODECS, parse_chain

__all__ = ["CODECS", "Chain", "Codec", "Encoded", "parse_chain"]
