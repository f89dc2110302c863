"""Codec names as the config spells them, and :func:`parse_chain` from a spec string to a :class:`Chain`.

A spec is codecs joined by ``+``, each ``name`` or ``name:argument`` (``bf16``, ``topk:0.1+int8``,
``qsgd:16``, ``int8:channel``); ``none`` (or an empty spec) is the empty chain. A factory gets the argument
(``None`` when absent) and the option's name for its errors.
"""
from __future__ import annotations

from typing import Callable

from fedrsu.fl.compression.codec import Chain, Codec
from fedrsu.fl.compression.floats import Bf16, Fp16
from fedrsu.fl.compression.int8 import int8_from_spec
from fedrsu.fl.compression.qsgd import qsgd_from_spec
from fedrsu.fl.compression.topk import topk_from_spec


def _no_argument(make: Callable[[], Codec], name: str) -> Callable[[str | None, str], Codec]:
    def factory(arg: str | None, option: str) -> Codec:
        if arg is not None:
            raise ValueError(f"{option}: codec '{name}' takes no argument (got '{name}:{arg}')")
        return make()
    return factory


CODECS: dict[str, Callable[[str | None, str], Codec]] = {
    "fp16": _no_argument(Fp16, "fp16"),
    "bf16": _no_argument(Bf16, "bf16"),
    "int8": int8_from_spec,  # int8, int8:tensor, int8:channel
    "topk": topk_from_spec,  # topk:0.1 (a fraction), topk:1000 (a count)
    "qsgd": qsgd_from_spec,  # qsgd (16 levels), qsgd:16, qsgd:16:512 (buckets of 512)
}


def parse_chain(spec: str | None, option: str) -> Chain:
    """The chain ``spec`` names; a ``ValueError`` naming ``option`` and the known codecs otherwise."""
    if spec is None or str(spec).strip() in ("", "none"):
        return Chain()
    if not isinstance(spec, str):
        raise ValueError(f"{option}: expected a codec spec string such as 'topk:0.1+int8', got {spec!r}")
    codecs = []
    for step in spec.split("+"):
        name, _, arg = step.strip().partition(":")
        if name not in CODECS:
            raise ValueError(f"{option}: unknown codec '{name}' in '{spec}' (known: {', '.join(sorted(CODECS))}, none)")
        codecs.append(CODECS[name](arg if arg else None, option))
    for before, after in zip(codecs, codecs[1:]):
        if before.values_shape((8,)) is None:
            raise ValueError(f"{option}: in '{spec}', '{before.name}' leaves no float32 values for '{after.name}' to "
                             "encode (only a codec that keeps float values, such as topk, can be followed)")
    return Chain(tuple(codecs))
