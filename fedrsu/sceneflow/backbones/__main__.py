"""``python -m fedrsu.sceneflow.backbones``: every registered backbone and preset with its parameter count."""
from __future__ import annotations

from dataclasses import dataclass

from fedrsu.sceneflow.backbones import backbone_names, backbone_spec, build_backbone, count_parameters


@dataclass(frozen=True)
class PresetRow:
    backbone: str
    preset: str
    parameters: int
    head_parameters: int
    head_prefixes: tuple[str, ...]
    published: int | None  # the original implementation's count, for the ``paper`` preset
    options: str


def rows() -> list[PresetRow]:
    out = []
    for name in backbone_names():
        spec = backbone_spec(name)
        for preset, options in spec.presets.items():
            model = build_backbone(name, preset)
            prefixes = tuple(model.head_prefixes)
            head = sum(p.numel() for n, p in model.named_parameters() if n.startswith(prefixes))
            opts = ", ".join(f"{k}={v}" for k, v in options.items()) or "published layer sizes"
            published = spec.published_parameters if preset == "paper" else None
            out.append(PresetRow(name, preset, count_parameters(model), head, prefixes, published, opts))
    return out


def main() -> None:
    print(f"{'backbone':<11} {'preset':<6} {'parameters':>11} {'published':>11} {'head':>9}  head prefixes / options")
    for r in rows():
        pub = f"{r.published:,}" if r.published else "-"
        print(f"{r.backbone:<11} {r.preset:<6} {r.parameters:>11,} {pub:>11} {r.head_parameters:>9,}  "
              f"{', '.join(r.head_prefixes)} / {r.options}")
    for name in backbone_names():
        print(f"{name}: {backbone_spec(name).paper}")


if __name__ == "__main__":
    main()
