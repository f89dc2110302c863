"""Scene-flow backbones behind one registry and one forward contract.

``model(pc1, pc2)`` with (B, N, 3) centred clouds returns a list of (B, N, 3) flow
predictions, the last being the final one (unrolled models return one per iteration).
Each backbone class declares ``head_prefixes``: the parameter-name prefixes of its head,
used by partial personalisation (FedPer / FedRep). ``python -m fedrsu.sceneflow.backbones`` lists
every backbone and preset with its parameter count.
"""
from fedrsu.sceneflow.backbones.registry import backbone_names, backbone_spec, build_backbone, count_parameters, register_backbone
from fedrsu.sceneflow.backbones import flownet3d, flowstep3d, pointpwc  # noqa: F401  (registers)

__all__ = ["backbone_names", "backbone_spec", "build_backbone", "count_parameters", "register_backbone"]
