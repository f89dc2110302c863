"""Apply a trained model to one point-cloud pair: ``python -m dashboards.predict MODEL PAIR``.

MODEL is one of

* a weights file as a run logs it (``model/global.npz``, ``model/client/<id>.npz``: the
  backbone's state dict as arrays), with the run's config to rebuild the backbone
  (:func:`fedrsu.sceneflow.model.build_model`): ``--config config.yaml`` (the run's ``config.yaml``
  artifact), ``--run RUN_ID`` (read from the MLflow store at ``--tracking-uri``), or a
  ``config.yaml`` found beside the file (a run's artifact directory);
* an MLflow model URI (``runs:/<id>/model``, ``models:/...``) or a local MLflow model directory:
  loaded with ``mlflow.pytorch.load_model`` where it is an MLflow PyTorch model; a
  ``runs:/<id>/model`` that holds only the raw weights falls back to its ``model/global.npz``
  and the run's ``config.yaml``; ``runs:/<id>/<path>.npz`` takes that weights file.

PAIR is an RSU-SF sample ``.npy`` (read with the restricted unpickler of
:mod:`fedrsu.data.rsusf.safe_npy`), a converted shard ``.parquet`` (``--row N`` or
``--pair-id ID``; row 0 by default), or an ``.npz`` with ``pc1`` / ``pc2`` (N, >=3), optional
ground truth ``flow`` (N1, 3), an optional ``dynamic`` (N1,) bool mask of the moving points
(give it for a moving sensor, where the ground truth carries the ego motion) and optional
``mask1_tracks_flow`` / ``mask2_tracks_flow``.

Each cloud is sampled to the model's ``data.num_points`` (``--points N``) and centred on pc1's
centroid exactly as the evaluation does (:func:`fedrsu.data.training.batching.sample_pair`,
with ``eval.tracked_share``); the sample is drawn from ``--seed``. Written to ``--out-dir``:
``<pair>_flow.npz`` (the sampled points in the input frame, the predicted flow, the point
indices, and the ground truth when given) and ``<pair>_flow.png``, the paper's Fig. 7 (source
black, source + flow blue where epe3d < 0.3 m, red elsewhere; a zero-flow panel beside it).
With ground truth it prints epe3d, accs, accr and outliers on all points and on the moving
points, next to zero flow. Bad input gives one ``error:`` line and exit status 2
(:mod:`fedrsu.common.cli_errors`); ``--verbose`` adds the traceback.

MLflow and the dashboards' figure code are imported inside functions only: this module is a
command-line entry point (the ``core-knows-no-ray`` contract names it).
"""
from __future__ import annotations

import argparse
import errno
import os
import re
import sys
import tempfile
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from fedrsu.common import params as P
from fedrsu.common import tracking_schema as S
from fedrsu.common.cli_errors import UsageError, check_out_dir, run_cli
from fedrsu.common.cli_options import check_numeric_options
from fedrsu.config import SEED_RANGE, ExperimentConfig, config_from_dict, load_config
from fedrsu.common.yaml_files import load_yaml_text
from fedrsu.data.pairs import ScenePair
from fedrsu.data.training.batching import pair_centre, pair_indices
from fedrsu.common.device import DEVICES, DeviceError, describe, resolve_device
from fedrsu.sceneflow.metrics import METRIC_NAMES, dynamic_mask, pair_metrics
from fedrsu.sceneflow.model import build_model
from fedrsu.common.precision import autocast

URI_RE = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:/")  # runs:/..., models:/..., s3://..., file:/...
CONFIG_SEARCH_DEPTH = 4  # parents of a weights file searched for the run's config.yaml (model/client/<a>/<b>.npz)
MAX_POINTS_FACTOR = 16  # points sampled per cloud: at most this many times the larger cloud of the pair
# every numeric option and its range (fedrsu.common.cli_options: the config's one rule for numbers)
NUMERIC_OPTIONS = {"--row": ("[0, 1000000000]", int), "--points": ("[1, 1000000]", int), "--seed": (SEED_RANGE, int)}


# ---------------------------------------------------------------------------- the pair


@dataclass
class InputPair:
    pair: ScenePair
    source: str  # what was read, for the console
    dynamic: np.ndarray | None = None  # (N1,) moving points, when the input names them


def _missing(path: Path) -> FileNotFoundError:
    return FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), str(path))


def _cloud(d: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    where = f"PAIR '{path}'"
    if key not in d:
        raise UsageError(f"the pair file has no '{key}' array (it has: {', '.join(sorted(d)) or 'nothing'})", where,
                         "give an .npz with pc1 and pc2 of shape (N, 3), optional flow (N1, 3)")
    a = d[key]
    if a.ndim != 2 or a.shape[1] < 3 or a.shape[0] == 0 or not np.issubdtype(a.dtype, np.number):
        raise UsageError(f"'{key}' has shape {a.shape} and dtype {a.dtype}, expected (N>0, >=3) numbers", where,
                         "store the xyz coordinates as an (N, 3) float array")
    xyz = a[:, :3].astype(np.float32)
    if not np.isfinite(xyz).all():
        raise UsageError(f"'{key}' contains NaN or infinite coordinates", where, "drop those points first")
    return xyz


def _bool_mask(d: dict[str, np.ndarray], key: str, n: int, path: Path) -> np.ndarray | None:
    """Boolean mask or integer indices into a cloud of ``n`` points, as a boolean mask."""
    if key not in d:
        return None
    a = d[key]
    where = f"PAIR '{path}'"
    if a.dtype == np.bool_ and a.shape == (n,):
        return a.copy()
    if np.issubdtype(a.dtype, np.integer) and a.ndim == 1 and (a.size == 0 or (a.min() >= 0 and a.max() < n)):
        mask = np.zeros(n, bool)
        mask[a] = True
        return mask
    raise UsageError(f"'{key}' is neither a ({n},) bool mask nor indices into the {n} points (shape {a.shape}, "
                     f"dtype {a.dtype})", where, f"store '{key}' as a bool array of one entry per point")


def _npz_pair(path: Path) -> InputPair:
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise UsageError(f"not a readable .npz of plain arrays ({type(exc).__name__}: {exc})", f"PAIR '{path}'",
                         "write it with numpy.savez(path, pc1=..., pc2=..., flow=...)") from exc
    pc1, pc2 = _cloud(d, "pc1", path), _cloud(d, "pc2", path)
    pair = ScenePair(pair_id=path.stem, pc1=pc1, pc2=pc2)
    if "flow" in d:
        flow = d["flow"]
        if flow.shape != (len(pc1), 3) or not np.issubdtype(flow.dtype, np.number) or not np.isfinite(flow).all():
            raise UsageError(f"'flow' has shape {flow.shape}, expected ({len(pc1)}, 3) finite numbers (one per pc1 point)",
                             f"PAIR '{path}'", "store the ground-truth flow of pc1, or leave 'flow' out")
        pair.flow = flow.astype(np.float32)
    pair.tracked1 = _bool_mask(d, "mask1_tracks_flow", len(pc1), path)
    pair.tracked2 = _bool_mask(d, "mask2_tracks_flow", len(pc2), path)
    dynamic = _bool_mask(d, "dynamic", len(pc1), path)
    return InputPair(pair, f"{path} (.npz)", dynamic)


def _npy_pair(path: Path) -> InputPair:
    from fedrsu.data.rsusf.safe_npy import load_sample_dict
    from fedrsu.data.rsusf.sample import is_camera_sample, parse_sample

    d = load_sample_dict(path)  # restricted unpickler: refuses anything but arrays and containers
    labelled = "flow" in d and not is_camera_sample(d)  # a camera sample's 'flow' is optical flow
    pair = parse_sample(path, "val" if labelled else "train", camera=False)
    return InputPair(pair, f"{path} (RSU-SF sample{', with ground truth' if labelled else ''})")


def _shard_pair(path: Path, row: int | None, pair_id: str | None) -> InputPair:
    from fedrsu.data.shards import read_shard

    shard = read_shard(path)
    where = f"PAIR '{path}'"
    if not shard.pairs:
        raise UsageError("the shard holds no pairs", where, "give another shard")
    if pair_id is not None:
        rows = [i for i, p in enumerate(shard.pairs) if p.pair_id == pair_id]
        if not rows:
            ids = ", ".join(p.pair_id for p in shard.pairs[:5])
            raise UsageError(f"no pair '{pair_id}' in the shard ({len(shard)} pairs: {ids}{', ...' if len(shard) > 5 else ''})",
                             f"--pair-id '{pair_id}'", "give a pair id of that shard, or --row N")
        row = rows[0]
    row = 0 if row is None else row
    if not 0 <= row < len(shard):
        raise UsageError(f"the shard has {len(shard)} pairs (rows 0-{len(shard) - 1})", f"--row {row}",
                         "give a row inside that range")
    pair = shard.pairs[row]
    return InputPair(pair, f"{path} row {row} (pair {pair.pair_id} of {shard.client}/{shard.split})")


def load_pair(path: str | Path, row: int | None = None, pair_id: str | None = None) -> InputPair:
    """The pair in ``path``: an RSU-SF ``.npy``, a shard ``.parquet`` entry or an ``.npz``."""
    path = Path(path)
    if not path.exists():
        raise _missing(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
    suffix = path.suffix.lower()
    if (row is not None or pair_id is not None) and suffix != ".parquet":
        raise UsageError("--row and --pair-id select an entry of a converted shard", f"PAIR '{path}'",
                         "give a shard .parquet, or drop --row / --pair-id")
    if suffix == ".npz":
        return _npz_pair(path)
    if suffix == ".npy":
        return _npy_pair(path)
    if suffix == ".parquet":
        return _shard_pair(path, row, pair_id)
    raise UsageError(f"unknown pair file type '{suffix or path.name}'", f"PAIR '{path}'",
                     "give an RSU-SF .npy sample, a shard .parquet (with --row/--pair-id) or an .npz with pc1/pc2")


def sample_for_model(pair: ScenePair, n_points: int, seed: int, tracked_share: float = 0.0) -> dict[str, np.ndarray]:
    """``n_points`` per cloud, centred on pc1's centroid as in evaluation (the same rule,
    :func:`~fedrsu.data.training.batching.pair_indices`), with the indices and the centre."""
    i1, i2 = pair_indices(pair, n_points, np.random.default_rng(seed), tracked_share)
    centre = pair_centre(pair)
    out = {"pc1": pair.pc1[i1] - centre, "pc2": pair.pc2[i2] - centre, "idx1": i1, "idx2": i2, "centre": centre}
    if pair.flow is not None:
        out["flow"] = pair.flow[i1]
    return out


# ---------------------------------------------------------------------------- the model


@dataclass
class LoadedModel:
    module: torch.nn.Module
    cfg: ExperimentConfig | None
    source: str  # what was loaded, for the console


def _mlflow_client(tracking_uri: str | None):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri)


def run_config(tracking_uri: str | None, run_id: str) -> ExperimentConfig:
    """A run's config: its ``config.yaml`` artifact (every trial run logs one)."""
    client = _mlflow_client(tracking_uri)
    client.get_run(run_id)  # MlflowException (no such run) -> one error line
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = client.download_artifacts(run_id, S.CONFIG_ARTIFACT, tmp)
        except Exception as exc:  # noqa: BLE001 - no artifact (a parent run, another tool's run)
            raise UsageError(f"run {run_id} has no {S.CONFIG_ARTIFACT} artifact", f"--run / MODEL run '{run_id}'",
                             "give a trial (child) run of a fedrsu sweep, or --config with the config file") from exc
        return config_from_dict(load_yaml_text(Path(path).read_text(), f"{S.CONFIG_ARTIFACT} of run {run_id}"))


def _config_beside(weights: Path) -> Path | None:
    for parent in list(weights.resolve().parents)[:CONFIG_SEARCH_DEPTH]:
        if (parent / S.CONFIG_ARTIFACT).is_file():
            return parent / S.CONFIG_ARTIFACT
    return None


def read_weights(path: Path) -> P.Params:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise UsageError(f"not a readable weights .npz ({type(exc).__name__}: {exc})", f"MODEL '{path}'",
                         "give a run's model/global.npz or model/client/<id>.npz") from exc


def fit_weights(module: torch.nn.Module, params: P.Params, cfg: ExperimentConfig, where: str) -> None:
    """Load ``params`` into ``module``; a weights file of another backbone or size is bad input."""
    state = module.state_dict()
    missing = sorted(set(state) - set(params))
    unexpected = sorted(set(params) - set(state))
    shapes = [k for k in state if k in params and tuple(np.shape(params[k])) != tuple(state[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} of its {len(state)} tensors missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} not in the model (e.g. {unexpected[0]})")
        if shapes:
            k = shapes[0]
            parts.append(f"{len(shapes)} of another shape (e.g. {k}: {tuple(np.shape(params[k]))} in the file, "
                         f"{tuple(state[k].shape)} in the model)")
        raise UsageError(f"the weights do not fit the backbone {cfg.model.backbone}/{cfg.model.preset}: "
                         + "; ".join(parts), where,
                         "give the config of the run that trained them (--config its config.yaml or --run RUN_ID)")
    P.set_params(module, params)


def _weights_model(path: Path, cfg: ExperimentConfig | None, config_source: str | None, where: str) -> LoadedModel:
    if cfg is None:
        beside = _config_beside(path)
        if beside is None:
            raise UsageError("a weights file needs the config of the run that trained it", where,
                             "give --config (the run's config.yaml) or --run RUN_ID with --tracking-uri")
        cfg, config_source = load_config(beside), str(beside)
    module = build_model(cfg)
    fit_weights(module, read_weights(path), cfg, where)
    return LoadedModel(module, cfg, f"{path} ({cfg.model.backbone}/{cfg.model.preset}, config {config_source})")


@contextmanager
def _tracking(tracking_uri: str | None) -> Iterator[None]:
    """MLflow's global tracking URI (which resolves ``runs:/`` and ``models:/``) for one load, then
    the one before (``set_tracking_uri`` also sets ``$MLFLOW_TRACKING_URI``)."""
    import mlflow

    if tracking_uri is None:
        yield
        return
    before = os.environ.get("MLFLOW_TRACKING_URI")
    mlflow.set_tracking_uri(tracking_uri)
    try:
        yield
    finally:
        mlflow.set_tracking_uri(before)


def _mlflow_model(uri: str, device: torch.device) -> torch.nn.Module:
    import mlflow.pytorch

    module = mlflow.pytorch.load_model(uri, map_location=device)
    if not isinstance(module, torch.nn.Module):
        raise UsageError(f"the MLflow model is a {type(module).__name__}, not a PyTorch module", f"MODEL '{uri}'",
                         "give a model logged with mlflow.pytorch")
    return module


def load_model(model: str, *, config: str | None = None, run_id: str | None = None,
               tracking_uri: str | None = None, device: torch.device = torch.device("cpu")) -> LoadedModel:
    """The backbone ``model`` names (see the module doc), with its config when one is known."""
    cfg: ExperimentConfig | None = None
    config_source = None
    if config is not None:
        cfg, config_source = load_config(config), config
    elif run_id is not None:
        cfg, config_source = run_config(tracking_uri, run_id), f"of run {run_id}"
    where = f"MODEL '{model}'"
    path = Path(model)
    if path.exists() or not URI_RE.match(model):
        if not path.exists():
            raise _missing(path)
        if path.is_dir():
            if not (path / "MLmodel").is_file():
                raise UsageError("a directory that is no MLflow model (no MLmodel file)", where,
                                 "give a weights .npz, an MLflow model directory or URI")
            return LoadedModel(_mlflow_model(str(path), device), cfg, f"{model} (MLflow model)")
        return _weights_model(path, cfg, config_source, where)
    # an MLflow URI
    m = re.match(r"^runs:/([^/]+)/?(.*)$", model)
    uri_run, artifact = (m.group(1), m.group(2).strip("/")) if m else (None, "")
    if cfg is None and uri_run is not None:
        try:
            cfg, config_source = run_config(tracking_uri, uri_run), f"of run {uri_run}"
        except UsageError:  # no config.yaml: an MLflow model still loads (then --points gives the size)
            pass
    if uri_run is not None and artifact.endswith(".npz"):
        return _download_weights(tracking_uri, uri_run, artifact, cfg, config_source, where)
    try:
        with_config = f", config {config_source}" if config_source else ""
        with _tracking(tracking_uri):
            module = _mlflow_model(model, device)
        return LoadedModel(module, cfg, f"{model} (MLflow PyTorch model{with_config})")
    except UsageError:
        raise
    except Exception as exc:  # noqa: BLE001 - a run that logged only the raw weights: take them
        if uri_run is None:
            raise
        fallback = f"{artifact}/{S.GLOBAL_MODEL}.npz" if artifact else S.model_artifact(S.GLOBAL_MODEL)
        try:
            return _download_weights(tracking_uri, uri_run, fallback, cfg, config_source, where)
        except Exception as exc2:  # noqa: BLE001
            raise UsageError(f"neither an MLflow PyTorch model ({' '.join(str(exc).split())[:200]}) nor a run with "
                             f"the weights {fallback} ({' '.join(str(exc2).split())[:200]})", where,
                             "check the run id and --tracking-uri") from exc2


def _download_weights(tracking_uri: str | None, run_id: str, artifact: str, cfg: ExperimentConfig | None,
                      config_source: str | None, where: str) -> LoadedModel:
    if cfg is None:
        cfg, config_source = run_config(tracking_uri, run_id), f"of run {run_id}"
    with tempfile.TemporaryDirectory() as tmp:
        local = Path(_mlflow_client(tracking_uri).download_artifacts(run_id, artifact, tmp))
        loaded = _weights_model(local, cfg, config_source, where)
    loaded.source = f"runs:/{run_id}/{artifact} ({cfg.model.backbone}/{cfg.model.preset}, config {config_source})"
    return loaded


@torch.no_grad()
def predict_flow(module: torch.nn.Module, sample: dict[str, np.ndarray], device: torch.device,
                 precision: str = "fp32") -> np.ndarray:
    """The model's (final) flow of the sampled pc1, (N, 3) float32, as evaluation runs it."""
    module.to(device).eval()
    pc1, pc2 = (torch.from_numpy(np.ascontiguousarray(sample[k])[None]).to(device) for k in ("pc1", "pc2"))
    with autocast(device, precision):
        out = module(pc1, pc2)
    if isinstance(out, (list, tuple)):
        out = out[-1]
    return out[0].float().cpu().numpy()


# ---------------------------------------------------------------------------- reporting


def metric_table(rows: dict[str, dict[str, float]], moving: int, total: int) -> str:
    """The metrics of each method on all points and on the moving points (epe3d in m, the rest as shares)."""
    head_all = "  ".join(f"{m:>8}" for m in METRIC_NAMES)
    lines = [f"{'':<10}  {'all points (' + str(total) + ')':<{len(head_all)}}   moving points ({moving})",
             f"{'method':<10}  {head_all}   {head_all}"]
    for name, m in rows.items():
        def cell(key: str) -> str:
            v = m.get(key, float("nan"))
            return f"{v:>8.4f}" if np.isfinite(v) else f"{'-':>8}"
        lines.append(f"{name:<10}  {'  '.join(cell(k) for k in METRIC_NAMES)}   "
                     f"{'  '.join(cell(k + '_dyn') for k in METRIC_NAMES)}")
    return "\n".join(lines)


def _safe_stem(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "pair"


def check_points(n: int, pair: ScenePair, given: bool) -> None:
    """``n`` points per cloud are drawn with replacement beyond a cloud's size: at most :data:`MAX_POINTS_FACTOR`
    times the larger cloud, so a typo never fills the memory with copies of the same points."""
    most = MAX_POINTS_FACTOR * max(len(pair.pc1), len(pair.pc2))
    if n > most:
        where = f"--points {n}" if given else f"data.num_points {n} of the model's config"
        raise UsageError(f"{n:,} points per cloud is more than {MAX_POINTS_FACTOR} x the pair's {most // MAX_POINTS_FACTOR:,} "
                         f"(pc1 {len(pair.pc1):,}, pc2 {len(pair.pc2):,})", where, f"give --points {most} or fewer")


def predict(args: argparse.Namespace) -> int:
    check_numeric_options(args, NUMERIC_OPTIONS)
    out_dir = check_out_dir(args.out_dir, "--out-dir")
    try:
        device = resolve_device(args.device)
    except DeviceError as exc:
        raise UsageError("no GPU is visible to this process", f"--device {args.device}",
                         "use --device auto (falls back to the CPU) or --device cpu") from exc
    inp = load_pair(args.pair, args.row, args.pair_id)
    loaded = load_model(args.model, config=args.config, run_id=args.run, tracking_uri=args.tracking_uri, device=device)
    cfg = loaded.cfg
    if args.points is None and cfg is None:
        raise UsageError("the model's number of points is unknown (no config)", f"MODEL '{args.model}'",
                         "give --points N, or the run's config with --config / --run")
    n = args.points if args.points is not None else cfg.data.num_points
    check_points(n, inp.pair, given=args.points is not None)
    tracked_share = cfg.eval.tracked_share if cfg is not None else 0.0
    precision = cfg.train.precision if cfg is not None else "fp32"
    pair = inp.pair
    sample = sample_for_model(pair, n, args.seed, tracked_share)
    pred = predict_flow(loaded.module, sample, device, precision)
    print(f"pair:   {inp.source}: pc1 {len(pair.pc1)} points, pc2 {len(pair.pc2)} points; "
          f"{n} sampled per cloud (seed {args.seed}), centred on pc1's centroid")
    print(f"model:  {loaded.source} on {describe(device)}")
    centre = sample["centre"]
    result: dict[str, Any] = {"pc1": sample["pc1"] + centre, "pc2": sample["pc2"] + centre, "flow_pred": pred,
                              "idx1": sample["idx1"], "idx2": sample["idx2"], "centre": centre,
                              "pair_id": np.array(pair.pair_id), "model": np.array(loaded.source)}
    gt = sample.get("flow")
    if gt is not None:
        dyn = inp.dynamic[sample["idx1"]] if inp.dynamic is not None else dynamic_mask(gt)
        result.update(flow=gt, dynamic=dyn)
        rows = {"model": pair_metrics(pred, gt, dynamic=dyn), "zero flow": pair_metrics(np.zeros_like(gt), gt, dynamic=dyn)}
        why = "the pair's 'dynamic' mask" if inp.dynamic is not None else "||flow|| >= 0.05 m"
        print(f"metrics (epe3d in m; accs, accr, outliers as shares; moving: {why}):")
        print(metric_table(rows, int(dyn.sum()), len(gt)))
    else:
        print("no ground-truth flow in the pair: no metrics")
    stem = _safe_stem(pair.pair_id)
    out_dir.mkdir(parents=True, exist_ok=True)
    flow_path = out_dir / f"{stem}_flow.npz"
    np.savez_compressed(flow_path, **result)
    print(f"wrote:  {flow_path} (pc1, pc2, flow_pred{', flow, dynamic' if gt is not None else ''}, idx1, idx2, centre)")
    if not args.no_figure:
        from dashboards.flow_figure import pair_figure

        panels = [("model", pred)] + ([("zero flow", np.zeros_like(pred))] if gt is not None else [])
        png = pair_figure(out_dir / f"{stem}_flow.png", sample["pc1"], sample["pc2"], panels, gt,
                          f"{pair.pair_id}: {n} points per cloud, bird's-eye view (centred on pc1)")
        print(f"wrote:  {png} (Fig. 7: source black, source + flow blue"
              + (" where epe3d < 0.3 m, red elsewhere)" if gt is not None else ", target pc2 grey)"))
    return 0


def _explain(exc: BaseException) -> str | None:
    """MLflow's errors (no such run, no such artifact, a store it cannot reach) are bad input."""
    if type(exc).__module__.startswith("mlflow"):
        return f"MLflow: {' '.join(str(exc).split())[:400]} (check the run id, the model URI and --tracking-uri)"
    return None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dashboards.predict", description=(
        "Apply a trained model to one point-cloud pair: write the predicted flow (.npz) and the paper's Fig. 7 "
        "picture (.png); with ground truth, print the metrics next to zero flow."))
    p.add_argument("model", metavar="MODEL",
                   help="weights .npz as a run logs it (model/global.npz), an MLflow model URI (runs:/<id>/model) "
                        "or an MLflow model directory")
    p.add_argument("pair", metavar="PAIR", help="RSU-SF sample .npy, shard .parquet, or .npz with pc1, pc2 [, flow, dynamic]")
    p.add_argument("--config", help="the run's config.yaml (to rebuild the backbone of a weights file)")
    p.add_argument("--run", metavar="RUN_ID", help="take the config from this MLflow run")
    p.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path.cwd() / 'mlflow.db'}",
                   help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else sqlite:///$PWD/mlflow.db)")
    p.add_argument("--row", type=int, help="row of the pair in a shard (default 0)")
    p.add_argument("--pair-id", help="pair id of the pair in a shard")
    p.add_argument("--points", type=int, help="points sampled per cloud (default: the config's data.num_points)")
    p.add_argument("--seed", type=int, default=0, help="seed of the point sample (default 0)")
    p.add_argument("--device", choices=DEVICES, default="auto", help="torch device (default auto)")
    p.add_argument("--out-dir", default="predictions", help="where the flow .npz and the .png go (default ./predictions)")
    p.add_argument("--no-figure", action="store_true", help="write no picture")
    p.add_argument("--verbose", action="store_true", help="print the traceback of an error")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_cli(lambda: predict(args), verbose=args.verbose, explain=_explain)


if __name__ == "__main__":
    sys.exit(main())
