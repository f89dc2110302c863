"""``fl.compression``: compressed client updates (and optionally downloads) whose encoded bytes are what
crosses the wire and what the simulated clock charges.

- :mod:`.codec`: the contract (:class:`Codec`, :class:`Encoded` with its exact ``nbytes``, :class:`Chain`);
- :mod:`.floats` (``fp16``, ``bf16``), :mod:`.int8`, :mod:`.topk`, :mod:`.qsgd`: the codecs, one module each
  (:mod:`.rounding`: their stochastic rounding; :mod:`.arguments`: parsing a codec's argument);
- :mod:`.registry`: the config's codec names and :func:`parse_chain`.
"""
from fedrsu.fl.compression.codec import Chain, Codec, Encoded
from fedrsu.fl.compression.registry import CODECS, parse_chain

__all__ = ["CODECS", "Chain", "Codec", "Encoded", "parse_chain"]
