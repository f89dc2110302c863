"""The MLflow model of a fedrsu backbone: a PyTorch model whose pyfunc flavour predicts scene flow.

A logged model directory holds the backbone module once (pickled, ``data/model.pth``) under two flavours:

- ``pytorch``: ``mlflow.pytorch.load_model(uri)`` returns the backbone module (``model(pc1, pc2)[-1]`` is the flow);
- ``python_function`` with this module as its loader: ``mlflow.pyfunc.load_model(uri).predict({"pc1": a, "pc2": b})``
  takes two (N, 3) float32 clouds and returns the final flow, an (N, 3) float32 array; so do ``mlflow models
  predict`` / ``serve`` (JSON ``{"inputs": {"pc1": [[x, y, z], ...], "pc2": [...]}}``) and the UI's usage snippet.

MLflow's own pyfunc flavour of a PyTorch model takes one tensor and refuses dict inputs; the backbones take two
clouds and return a list of flows, so the pyfunc loader here is a custom one (MLflow's "custom flavour" route,
``loader_module``). Loading either flavour unpickles fedrsu's backbone classes: the model needs the ``fedrsu``
package installed where it is served (``pip install -e .`` of this checkout, or ``--env-manager local`` there).
"""
from __future__ import annotations

from typing import Any

import numpy as np

INPUTS = ("pc1", "pc2")
OUTPUT = "flow"


def centred(pc1: np.ndarray, pc2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both clouds shifted by pc1's centroid, as the clients sample pairs (flow does not change with the shift)."""
    centre = pc1.mean(axis=0, dtype=np.float64).astype(np.float32)  # fedrsu.data.training.batching.pair_centre
    return pc1 - centre, pc2 - centre


class FlowPredictor:
    """The pyfunc model: the backbone module called on one pair, its last flow returned."""

    def __init__(self, module: Any, device: str = "cpu"):
        self.module, self.device = module, device

    def get_raw_model(self) -> Any:
        return self.module

    def predict(self, data: Any, params: dict[str, Any] | None = None) -> np.ndarray:
        """``{"pc1": (N, 3), "pc2": (M, 3)}`` float32 clouds (raw or centred) -> the (N, 3) float32 flow of pc1."""
        import torch

        if not isinstance(data, dict) or any(k not in data for k in INPUTS):
            raise TypeError(f"a fedrsu flow model takes a dict of the two clouds {INPUTS}, got {type(data).__name__}")
        clouds = [np.asarray(data[k], np.float32) for k in INPUTS]
        for name, cloud in zip(INPUTS, clouds):
            if cloud.ndim != 2 or cloud.shape[1] != 3 or not len(cloud):
                raise ValueError(f"input {name!r}: expected an (N, 3) point cloud, got shape {cloud.shape}")
        pc1, pc2 = (torch.from_numpy(c[None]).to(self.device) for c in centred(*clouds))
        with torch.no_grad():
            flow = self.module(pc1, pc2)[-1]
        return flow[0].cpu().numpy().astype(np.float32)


def _load_pyfunc(data_path: str, model_config: dict[str, Any] | None = None) -> FlowPredictor:
    """MLflow's pyfunc entry (``loader_module``): the pickled backbone of ``data_path`` (MLflow's PyTorch loader:
    its device choice and its pickle guard) behind :class:`FlowPredictor`."""
    import mlflow.pytorch

    wrapper = mlflow.pytorch._load_pyfunc(data_path, model_config)
    module = wrapper.get_raw_model().eval()
    return FlowPredictor(module, wrapper.device)


def save_model(path: str, mlflow_model: Any, pytorch_model: Any, **kwargs: Any) -> None:
    """The flavour hook of ``mlflow.models.Model.log(flavor=this module, pytorch_model=..., ...)``: MLflow's PyTorch
    model (``kwargs`` are ``mlflow.pytorch.save_model``'s), its pyfunc flavour loaded by this module instead."""
    import os

    import mlflow.pytorch
    from mlflow.models.model import MLMODEL_FILE_NAME

    kwargs.pop("validate_serving_input", None)  # Model.log's own switch, not a save option
    mlflow.pytorch.save_model(pytorch_model, path, mlflow_model=mlflow_model, **kwargs)
    mlflow_model.flavors["python_function"]["loader_module"] = __name__
    mlflow_model.save(os.path.join(path, MLMODEL_FILE_NAME))
