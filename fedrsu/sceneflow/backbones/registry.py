"""Backbone registry: name -> builder with named presets (``tiny`` for tests, ``paper``)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

from torch import nn

from fedrsu.sceneflow.backbones.layers import use_fused_kernels
from fedrsu.common.configtools import ConfigError


@dataclass(frozen=True)
class BackboneSpec:
    name: str
    builder: Callable[..., nn.Module]
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)
    paper: str = ""
    published_parameters: int | None = None  # the original implementation's count (its ``paper`` preset)


_REGISTRY: dict[str, BackboneSpec] = {}


def register_backbone(name: str, presets: dict[str, dict[str, Any]], paper: str = "",
                      published_parameters: int | None = None) -> Callable:
    """Class/function decorator registering a backbone builder and its presets."""

    def deco(builder: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        if name in _REGISTRY:
            raise ValueError(f"backbone '{name}' is registered twice")
        _REGISTRY[name] = BackboneSpec(name, builder, dict(presets), paper, published_parameters)
        return builder

    return deco


def backbone_names() -> list[str]:
    return sorted(_REGISTRY)


def backbone_spec(name: str) -> BackboneSpec:
    if name not in _REGISTRY:
        raise ConfigError("model.backbone", f"unknown backbone '{name}'; registered: {', '.join(backbone_names())}")
    return _REGISTRY[name]


def build_backbone(name: str, preset: str = "tiny", fused: bool | None = None, **options: Any) -> nn.Module:
    """Instantiate backbone ``name`` with preset ``preset`` and keyword overrides.

    ``fused`` (any backbone): the fused layer kernels (True) or the textbook computation (False)
    of :mod:`fedrsu.sceneflow.backbones.layers`, same function and parameters; None: ``FEDRSU_FUSED``'s default.
    """
    spec = backbone_spec(name)
    if preset not in spec.presets:
        raise ConfigError("model.preset", f"backbone '{name}' has no preset '{preset}'; presets: {', '.join(spec.presets)}")
    if fused is not None and not isinstance(fused, bool):
        raise ConfigError("model.options", f"backbone '{name}': fused must be true or false, got {fused!r}")
    kwargs = {**spec.presets[preset], **options}
    try:
        model = spec.builder(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError("model.options", f"backbone '{name}' (preset '{preset}'): {exc}") from exc
    if fused is not None:
        use_fused_kernels(model, fused)
    return model


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
