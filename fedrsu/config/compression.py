"""``fl.compression``: the codec chains a client's upload (and optionally the server's download) is sent
through, and error feedback.

``upload`` / ``download`` are chain specs (``none``, ``bf16``, ``fp16``, ``int8``, ``topk:0.1+int8``,
``qsgd:16``: codecs joined by ``+``, :func:`fedrsu.fl.compression.parse_chain`); each is a grid axis like
any other key (``fl.compression.upload: [none, bf16, qsgd:16]``). The codec names are checked where the
codec registry is known (:func:`fedrsu.fl.compression.transport.check_compression`, which the sweep runs
for every trial before anything starts), since this floor imports no FL code. ``error_feedback``: each
client adds what its last encodings lost (its residual, client state) to its next update before encoding
(Stich et al. 2018; Karimireddy et al. 2019); refused without a lossy upload chain, where the residual
would always be zero.
"""
from __future__ import annotations

from dataclasses import dataclass

from fedrsu.common.configtools import ConfigError, check_fields

NONE = "none"


def is_none(spec: str) -> bool:
    """True for the empty chain (``none`` or an empty string)."""
    return str(spec).strip() in ("", NONE)


@dataclass(frozen=True)
class CompressionConfig:
    upload: str = NONE  # the chain each client's update (its delta from what it received) is encoded with
    download: str = NONE  # the chain the server's broadcast weights are encoded with
    error_feedback: bool = False  # keep each client's residual (what encoding lost) and add it to its next update

    def __post_init__(self) -> None:
        check_fields(self, "fl.compression")
        if self.error_feedback and is_none(self.upload):
            raise ConfigError("fl.compression.error_feedback", "needs a lossy fl.compression.upload chain (e.g. "
                              "'topk:0.1+int8'); with 'none' nothing is lost, so there is no residual to feed back")

    @property
    def enabled(self) -> bool:
        return not (is_none(self.upload) and is_none(self.download))
