"""The sweep driver: expand a grid, start/connect Ray, set up MLflow, run (or resume) a Tune grid.

Runs on the machine that launched ``python -m fedrsu.sweep`` (or, under ``ray job
submit``, on the head node). It validates every trial and its resources before the first
actor starts, so configuration and capacity errors never become hangs.

Each trial is one point of the expanded grid (exclusions applied), passed to Tune as an
index plus its axis values, so the trainable sees ``config["fl.algorithm"]`` etc. and the
trial's name says what it runs. Every trial reserves its server and client actors in its
placement group; Tune starts a trial only once its whole group is placed, so concurrent
trials never wait on each other's actors. A sweep writes ``fedrsu_sweep.json`` into its
Tune experiment directory (grid, overrides, trial fingerprint, MLflow ids, the nodes it was
planned for) so that ``--resume`` continues the same Tune experiment and the same MLflow parent run.

Before Ray starts, :func:`preflight` checks that every client of every trial has its data
(:mod:`fedrsu.data.preflight`). ``--storage`` is a local path or a URI of pyarrow's filesystems
(``s3://bucket/prefix``, ``gs://...``, ``file://...``): Tune gets it with its filesystem, and the
state file, ``--resume`` and :func:`find_sweep` read and write there (:class:`Storage`). The
console shows fedrsu's progress and tables; the actors' and Ray's lines only with
``console_verbose`` (:func:`console`).

Trials are planned for the nodes' CPUs, GPUs and memory together (``actors.resources``); a
local Ray started here sizes its object store from the largest trial's uploads
(:func:`object_store_bytes`).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

import ray
from ray import tune
from ray.tune.logger import JsonLoggerCallback

from fedrsu.common import tracking_schema as S
from fedrsu.fl.algorithms import build_algorithm
from fedrsu.config import ConfigError
from fedrsu.data.digests import record_digest
from fedrsu.data.preflight import ClientNeed, needs_from_specs, require_client_data
from fedrsu.runs.grid import DEFAULT_MAX_TRIALS, GridSpec, fingerprint, grid_name, load_grid
from fedrsu.fl.plan import plan_clients

from actors.local_ray import check_local_auth, init_local_ray
from actors.launch import node_cpus, node_gpus, node_memory, num_client_actors, num_clients
from actors.progress import SweepProgress
from actors.resume import check_same_grid, edited_grid, recorded_grid
from actors.startup_checks import Storage, check_storage, check_tracking, claim_sweep_dir, is_uri, open_storage
from actors.resources import GiB, MiB, ResourceError, TrialResources, derive_resources, make_nodes, model_bytes, trial_copies
from actors.runs_view import save_runs_view
from actors.tracking import close_parent_run, prepare_experiment, reopen_parent_run, start_parent_run
from actors.trial import SWEEP_KEY, TRIAL_KEY, NoRetryOnDeterministicErrors, PlannedTrial, fedrsu_trial
from actors.trial_failures import failure_lines

DEFAULT_OBJECT_STORE = 512 * 1024**2  # the floor of a local Ray's object store
OBJECT_STORE_COPIES = 3  # a round's weights in the store at once, per client: the broadcast, its upload, a spare
OBJECT_STORE_RAM_SHARE = 0.3  # the cap: this share of the machine's RAM
INDEX_KEY = "fedrsu_trial_index"
STATE_FILE = "fedrsu_sweep.json"


@dataclass
class SweepResult:
    grid: GridSpec
    tracking_uri: str
    experiment_id: str
    parent_run_id: str
    num_trials: int
    errors: list[str]
    wall_s: float
    path: str = ""  # the Tune experiment directory (what --resume continues)
    interrupted: bool = False
    finished: int = 0


@dataclass
class SweepState:
    """What ``--resume`` needs to continue a sweep exactly: saved next to Tune's own state."""

    grid_path: str
    grid_name: str
    preset: str | None
    overrides: list[str]
    fingerprint: str
    trial_names: list[str]
    tracking_uri: str
    experiment_id: str
    parent_run_id: str
    node_cpus: list[float]
    created: float = field(default_factory=time.time)
    node_gpus: list[float] | None = None  # aligned with node_cpus (None: a state saved before GPUs were planned)
    node_memory: list[float] | None = None
    points: list[dict[str, Any]] = field(default_factory=list)  # a search: each finished grid point's PointResult
    register_model: str | None = None  # --register-model: the registered model each trial's global model joins
    # what --resume rebuilds the sweep from (actors.resume), whatever the working directory and wherever the preset
    # lives: the grid file's text, and the resolved preset's file and text (None: a record written before these)
    grid_source: str | None = None
    preset_path: str | None = None
    preset_source: str | None = None

    def save(self, exp_dir: "Path | str | Storage") -> None:
        """Write the state file into ``exp_dir``: a local directory or a :class:`Storage` (``s3://``...)."""
        open_storage(exp_dir).child(STATE_FILE).write_text(json.dumps(asdict(self), indent=1))

    @classmethod
    def load(cls, exp_dir: "Path | str | Storage") -> "SweepState":
        path = open_storage(exp_dir).child(STATE_FILE)
        try:
            return cls(**json.loads(path.read_text()))
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError("--resume", f"{exp_dir} is not a fedrsu sweep directory (cannot read {path}: {exc})") from exc


VERBOSE_ENV = "FEDRSU_VERBOSE"  # the server actor logs its round lines when set (actors.server_actor)
QUIET_LOGGERS = ("mlflow.store.db.utils", "alembic", "ray._private.authentication.authentication_token_setup")
# Tune's tracebacks of a failed trial: the sweep prints one line per failed trial instead (actors.trial_failures)
TRIAL_FAILURE_RECORDS = {"ray.tune.execution.tune_controller": "Trial task failed", "ray.tune.tune": "Trials did not complete"}


class _Below(logging.Filter):
    def __init__(self, level: int):
        super().__init__()
        self.level = level

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= self.level


class _Without(logging.Filter):
    """Drops the records whose message starts with ``prefix``."""

    def __init__(self, prefix: str):
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.prefix)


ANSI_CODE = re.compile(r"\x1b\[[0-9;]*m")


class _Plain(logging.Filter):
    """Strips colour codes from a record's message (Ray's own driver lines embed them)."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if "\x1b[" in text:
            record.msg, record.args = ANSI_CODE.sub("", text), None
        return True


@contextmanager
def console(verbose: bool = False, tune_loggers: bool = False, tune_verbose: int = 0) -> Iterator[None]:
    """The sweep's console: fedrsu's progress and tables; Ray's, Tune's and MLflow's chatter only
    with ``verbose``. Sets (and afterwards restores) the environment that Ray and Tune read:
    Tune's CSV/TensorBoard loggers off unless ``tune_loggers`` (the sweep keeps the JSON one:
    Tune reads its results back from ``result.json``), Tune's start banner off,
    no colour codes on forwarded worker lines (for the rest of the process) and on Ray's own driver lines when
    stdout is not a terminal, and
    :data:`VERBOSE_ENV` for the actors a local Ray starts."""
    env = {"TUNE_DISABLE_AUTO_CALLBACK_LOGGERS": "0" if tune_loggers else "1"}
    if tune_verbose == 0:
        env["RAY_AIR_NEW_OUTPUT"] = "0"  # the legacy reporter prints nothing at verbose=0 (the new one prints a banner)
    if not sys.stdout.isatty():
        env["RAY_COLOR_PREFIX"] = "0"
    if verbose:
        env[VERBOSE_ENV] = "1"
    # RAY_COLOR_PREFIX stays set once the console ends: the process's stdout is still no terminal, and Ray forwards
    # actor lines until it disconnects (e.g. a killed actor's last traceback, after the sweep returned)
    saved = {k: os.environ.get(k) for k in env if k != "RAY_COLOR_PREFIX"}
    for k, v in env.items():
        if k == "RAY_COLOR_PREFIX" or k not in os.environ:  # what the user set explicitly wins
            os.environ[k] = v
    filters = []
    if not verbose:
        for name in QUIET_LOGGERS:
            f = _Below(logging.WARNING if "authentication" not in name else logging.ERROR)
            logging.getLogger(name).addFilter(f)
            filters.append((name, f))
        for name, prefix in TRIAL_FAILURE_RECORDS.items():
            f = _Without(prefix)
            logging.getLogger(name).addFilter(f)
            filters.append((name, f))
    plain = []
    if not sys.stdout.isatty():
        for handler in logging.getLogger("ray").handlers:
            f = _Plain()
            handler.addFilter(f)
            plain.append((handler, f))
    try:
        yield
    finally:
        for name, f in filters:
            logging.getLogger(name).removeFilter(f)
        for handler, f in plain:
            handler.removeFilter(f)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def connect_ray(address: str | None, num_cpus: int | None, object_store_memory: int | None,
                verbose: bool = False, allow_unauthenticated: bool = False) -> bool:
    """Connect to ``address`` / ``RAY_ADDRESS`` or start a small local Ray; True if we started it.

    A local Ray listens on 127.0.0.1 only and keeps token authentication on (``actors.local_ray``;
    ``allow_unauthenticated``: ``--allow-unauthenticated-ray``); a cluster's nodes have the
    addresses and the authentication its ``ray start`` gave them.

    Without ``verbose`` a local Ray forwards no worker output (trial errors still reach the
    driver through Tune), and Ray's own driver logger shows warnings only; on a cluster the
    workers' INFO lines (the server's rounds, Tune's checkpoint lines) are dropped by a WARNING
    logging level for the job's workers."""
    if ray.is_initialized():
        return False
    level = logging.INFO if verbose else logging.WARNING
    if address or os.environ.get("RAY_ADDRESS"):
        kwargs: dict[str, Any] = {}
        if not verbose:
            kwargs["logging_config"] = ray.LoggingConfig(log_level="WARNING")
        elif "RAY_JOB_CONFIG_JSON_ENV_VAR" not in os.environ:  # under `ray job submit` the job's runtime env rules
            kwargs["runtime_env"] = {"env_vars": {VERBOSE_ENV: "1"}}
        ray.init(address=address or None, log_to_driver=True, logging_level=level, **kwargs)
        return False
    init_local_ray(allow_unauthenticated, num_cpus=num_cpus, include_dashboard=False, log_to_driver=verbose,
                   logging_level=level, object_store_memory=object_store_memory or DEFAULT_OBJECT_STORE)
    return True


def ram_bytes() -> int:
    """This machine's physical memory."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def object_store_bytes(grid: GridSpec) -> int:
    """The object store a local Ray needs so that a round of the largest trial does not spill:
    :data:`OBJECT_STORE_COPIES` x clients x the model's bytes (PointPWC-Net ``paper``, 21
    actors: ~1.9 GiB), at least :data:`DEFAULT_OBJECT_STORE`, at most :data:`OBJECT_STORE_RAM_SHARE`
    of this machine's RAM."""
    need = max((OBJECT_STORE_COPIES * num_clients(t.config) * model_bytes(t.config) for t in grid.trials()),
               default=0)
    cap = int(OBJECT_STORE_RAM_SHARE * ram_bytes())
    return max(DEFAULT_OBJECT_STORE, min(int(math.ceil(need / MiB)) * MiB, cap))


def trial_plan(grid: GridSpec, cpus: list[float], gpus: list[float] | None = None,
               memory: list[float] | None = None) -> list[TrialResources]:
    """Each trial's resources on this cluster (raises before anything starts if impossible)."""
    return [derive_resources(t.config, num_client_actors(t.config, cpus, gpus), cpus, gpus, memory) for t in grid.trials()]


def plan_resources(grid: GridSpec, cpus: list[float], gpus: list[float] | None = None,
                   memory: list[float] | None = None) -> list[dict[str, Any]]:
    """Per trial: its actors, bundles, totals (CPUs, GPUs, memory) and how many such trials run at once."""
    out = []
    for t, res in zip(grid.trials(), trial_plan(grid, cpus, gpus, memory)):
        out.append({"trial": t.name, "actors": res.num_clients + 1, "client_cpus": res.client_cpus,
                    "server_cpus": res.server_cpus, "total_cpus": res.total_cpus, "client_gpus": res.client_gpus,
                    "total_gpus": res.total_gpus, "client_memory": res.client_memory, "total_memory": res.total_memory,
                    "model_bytes": res.model_bytes, "fit_window": t.config.runtime.max_concurrent_fits or res.fit_window,
                    "bundles": res.bundles, "concurrent": copies_that_fit(res.bundles[1:], cpus, gpus, memory)})
    return out


def copies_that_fit(bundles: list[dict[str, float]], cpus: list[float], gpus: list[float] | None = None,
                    memory: list[float] | None = None) -> int:
    """How many trials with these bundles the nodes (``cpus``, ``gpus``, ``memory`` bytes; aligned
    lists) hold at once: CPUs, GPUs and memory together, first fit, largest bundle first."""
    return trial_copies(bundles, make_nodes(cpus, gpus, memory))


def preflight(grid: GridSpec) -> None:
    """Check, before Ray starts, that every client of every trial has its data (converted shards:
    the directory, each client's shards, their schema); raise :class:`DataPreflightError` (a
    ``ConfigError``: exit 2, never retried) naming every missing client and the fixes. One check
    per shard directory covers all the trials that read it."""
    by_dir: dict[str, tuple[Any, dict[str, ClientNeed], list[str]]] = {}
    for t in grid.trials():
        cfg = t.config
        if cfg.data.source != "shards":
            continue
        _, needs, names = by_dir.setdefault(str(cfg.data.shard_dir), (cfg.data, {}, []))
        for n in needs_from_specs(plan_clients(cfg, build_algorithm(cfg.fl.algorithm, cfg.fl.hparams)).specs):
            old = needs.get(n.client_id)
            needs[n.client_id] = n if old is None else ClientNeed(n.client_id, old.train or n.train,
                                                                   old.evaluate or n.evaluate)
        names.append(t.name)
    for data, needs, names in by_dir.values():
        what = f"trial '{names[0]}'" + (f" (and {len(names) - 1} more trial(s) of grid '{grid.name}')" if len(names) > 1 else "")
        require_client_data(data, list(needs.values()), what)


def find_sweep(storage: "Path | str | Storage", grid_name: str) -> Storage:
    """The most recently started sweep of ``grid_name`` under ``storage`` (local or a URI)."""
    storage = open_storage(storage)
    found = []
    for exp_dir in storage.subdirs():
        if not exp_dir.child(STATE_FILE).exists():
            continue
        try:
            state = SweepState.load(exp_dir)
        except ConfigError:
            continue
        if state.grid_name == grid_name:
            found.append((state.created, exp_dir.uri, exp_dir))
    if not found:
        raise ConfigError("--resume", f"no sweep of grid '{grid_name}' to resume under {storage} "
                                      "(give its directory: --resume STORAGE/NAME, or --storage)")
    return max(found, key=lambda f: f[:2])[2]


def sweep_fingerprint(grid: GridSpec) -> str:
    """What a sweep runs: its trials' configs and, for a search, the search (``--resume`` requires the same)."""
    base = fingerprint(grid.trials())
    return base if grid.search is None else f"{base}:{record_digest(dataclasses.asdict(grid.search), 16)}"


def _completed(result, trials) -> bool:
    """A trial is complete once it reported its run done (every round, or its round protocol ended it early);
    a trial of a sweep started before that report existed, once it reported its last round."""
    metrics, i = result.metrics or {}, (result.config or {}).get(INDEX_KEY)
    if metrics.get(S.RUN_DONE):
        return True
    return isinstance(i, int) and int(metrics.get(S.ROUND, -1)) + 1 >= trials[i].config.fl.rounds


def _point_sampler(points: list[dict[str, Any]], key: str):
    return tune.sample_from(lambda config: points[config[INDEX_KEY]][key])


def _trainable():
    def resources(tune_cfg: dict[str, Any]) -> tune.PlacementGroupFactory:
        res = tune_cfg[TRIAL_KEY].resources
        return tune.PlacementGroupFactory(res.bundles, strategy=res.strategy)

    return tune.with_resources(fedrsu_trial, resources)


def _run_config(name: str, storage: Storage, callbacks: list, max_failures: int, verbose: int) -> tune.RunConfig:
    return tune.RunConfig(name=name, storage_path=storage.path, storage_filesystem=storage.fs, verbose=verbose,
                          callbacks=callbacks,
                          failure_config=tune.FailureConfig(max_failures=max_failures),
                          checkpoint_config=tune.CheckpointConfig(num_to_keep=2))


def _new_tuner(prefix: str, labels: list[str], points: list[dict[str, Any]], planned: list[PlannedTrial],
               sweep: dict[str, Any], name: str, storage_path: Storage, max_concurrent: int | None, max_failures: int,
               callbacks: list, verbose: int) -> tune.Tuner:
    """A Tune experiment of exactly these trials (``labels``, their axis values ``points``, their ``planned``
    configs and resources), one per grid point, named ``<prefix>-<index>-<label>``."""
    space: dict[str, Any] = {INDEX_KEY: tune.grid_search(list(range(len(planned)))), SWEEP_KEY: sweep,
                             TRIAL_KEY: tune.sample_from(lambda config: planned[config[INDEX_KEY]])}
    for key in dict.fromkeys(k for p in points for k in p):
        space[key] = _point_sampler(points, key)
    return tune.Tuner(
        _trainable(),
        param_space=space,
        tune_config=tune.TuneConfig(
            max_concurrent_trials=max_concurrent,
            trial_name_creator=lambda t: f"{prefix}-{t.config[INDEX_KEY]:03d}-{labels[t.config[INDEX_KEY]]}",
            trial_dirname_creator=lambda t: f"{t.config[INDEX_KEY]:03d}_{t.trial_id}",
            # a finished trial's trainable process (torch, MLflow and fedrsu imported) runs the next trial
            # that asks for the same bundles (the smoke grid: all of them); its actors are per trial
            reuse_actors=True,
        ),
        run_config=_run_config(name, storage_path, callbacks, max_failures, verbose),
    )


@dataclass(frozen=True)
class SweepOptions:
    """What the caller of :func:`run_sweep` (or ``python -m fedrsu.sweep``) asked for."""

    grid_path: str | Path
    overrides: list[str] | tuple[str, ...] | None = None
    preset: str | None = None
    address: str | None = None
    tracking_uri: str | None = None
    storage: str | Path | None = None
    project_dir: str | Path | None = None
    max_concurrent: int | None = None
    max_failures: int = 1
    num_cpus: int | None = None
    object_store_memory: int | None = None
    resume: bool | str | Path = False
    progress_interval_s: float = 10.0
    verbose: int = 0
    console_verbose: bool = False
    then_seeds: tuple[int, ...] | None = None  # a search: rerun each point's best configuration with these seeds
    max_trials: int | None = DEFAULT_MAX_TRIALS  # a grid that expands to more trials is refused unexpanded
    register_model: str | None = None  # each trial's final global model registered under this name
    allow_unauthenticated_ray: bool = False  # a local Ray may start with RAY_AUTH_MODE=disabled

    def check(self) -> None:
        """Options that are wrong on their own (before anything is read or started)."""
        if not (self.address or os.environ.get("RAY_ADDRESS") or ray.is_initialized()):  # a local Ray will start
            check_local_auth(self.allow_unauthenticated_ray)
        if self.max_concurrent is not None and self.max_concurrent < 1:
            raise ConfigError("--max-concurrent", f"must be at least 1, got {self.max_concurrent} (leave it out to run "
                                                  "as many trials at once as the cluster holds)")
        if self.max_failures < -1:
            raise ConfigError("--max-failures", f"must be -1 (retry forever), 0 or more, got {self.max_failures}")
        if self.register_model is not None and (why := S.registered_model_name_error(self.register_model)):
            raise ConfigError("--register-model", why)

    @property
    def project(self) -> Path:
        return Path(self.project_dir or os.getcwd()).resolve()


@dataclass
class ResolvedSweep:
    """What will run: the expanded grid, its tracking store, and the Tune experiment directory
    (``storage`` / ``name``); ``state``: the stored record of the sweep being resumed (None: a new sweep)."""

    grid: GridSpec
    tracking_uri: str
    storage: Storage
    name: str
    state: SweepState | None

    @property
    def exp_dir(self) -> Storage:
        return self.storage.child(self.name)


def _resumed_dir(opts: SweepOptions, storage: Storage) -> Storage:
    """The directory of the sweep ``--resume`` continues: the latest of the grid, or the one named."""
    if opts.resume is True:
        return find_sweep(storage, grid_name(opts.grid_path))
    if storage.remote and not is_uri(str(opts.resume)):  # a sweep name under a remote --storage
        return storage.child(str(opts.resume).strip("/"))
    return open_storage(opts.resume)


def resolve_sweep(opts: SweepOptions) -> ResolvedSweep:
    """Load (or, resuming, reload and match) the grid, check its data, storage and tracking store; nothing
    is started and nothing is written. A resumed sweep reuses its stored overrides and preset unless new
    ones are given, and must expand to the same trials (same fingerprint)."""
    storage = open_storage(opts.storage if opts.storage else opts.project / "ray_results")
    if not opts.resume:
        grid = load_grid(opts.grid_path, opts.overrides or (), opts.preset, opts.max_trials)
        resolved = ResolvedSweep(grid, opts.tracking_uri or S.default_tracking_uri(opts.project), storage, "", None)
        preflight(grid)
        check_storage(storage)
    else:
        exp_dir = _resumed_dir(opts, storage)
        state = SweepState.load(exp_dir)
        check_same_grid(opts.grid_path, state, exp_dir)
        grid = recorded_grid(opts.grid_path, state, opts.overrides, opts.preset, opts.max_trials)
        for g in filter(None, (grid, edited_grid(opts.grid_path, state, opts.overrides, opts.preset,
                                                      opts.max_trials))):
            if sweep_fingerprint(g) != state.fingerprint:
                raise ConfigError("--resume", f"grid {opts.grid_path} (with overrides {list(g.overrides)}) no longer expands "
                                              f"to the trials of the sweep in {exp_dir}; rerun without --resume to start a new sweep")
        if opts.tracking_uri and opts.tracking_uri != state.tracking_uri:
            raise ConfigError("--tracking-uri", f"the sweep in {exp_dir} tracks to {state.tracking_uri}, not {opts.tracking_uri}")
        if opts.register_model and opts.register_model != state.register_model:
            raise ConfigError("--register-model", f"the sweep in {exp_dir} registers its models "
                                                  f"{'as ' + repr(state.register_model) if state.register_model else 'nowhere'}, "
                                                  f"not as {opts.register_model!r}; rerun without --register-model")
        resolved = ResolvedSweep(grid, state.tracking_uri, exp_dir.parent, exp_dir.name, state)
        preflight(grid)
        if resolved.storage.remote:
            check_storage(resolved.storage)
    check_tracking(resolved.tracking_uri)  # before Ray starts and before any MLflow run exists
    return resolved


Nodes = tuple[list[float], list[float] | None, list[float] | None]  # CPUs, GPUs, memory of each node


def plan_trials(sweep: ResolvedSweep, here: Nodes) -> list[TrialResources]:
    """Each trial's resources, derived once and passed to every trial; a resumed trial keeps the bundles it was
    planned with. Raises before anything is created when this cluster cannot place a trial."""
    state = sweep.state
    planned_for = (state.node_cpus, state.node_gpus, state.node_memory) if state else here
    resources = trial_plan(sweep.grid, *planned_for)
    for t, res in zip(sweep.grid.trials(), resources):
        if copies_that_fit(res.bundles[1:], *here) < 1:
            raise ResourceError(f"trial {t.name} reserves {_totals(res)} in {res.num_clients + 1} bundles "
                                f"(planned for nodes {planned_for[0]} CPUs, {planned_for[1]} GPUs), which this "
                                f"cluster ({here[0]} CPUs, {here[1]} GPUs) cannot place")
    return resources


def open_parent_run(sweep: ResolvedSweep, here: Nodes, opts: SweepOptions) -> SweepState:
    """The sweep's MLflow parent run (RUNNING from here on): a new one, with the sweep's state file written,
    or the resumed sweep's, reopened."""
    if sweep.state is not None:
        reopen_parent_run(sweep.tracking_uri, sweep.state.parent_run_id)
        return sweep.state
    grid, trials = sweep.grid, sweep.grid.trials()
    exp_id = prepare_experiment(sweep.tracking_uri, grid.experiment, artifact_root=opts.project / "mlartifacts")
    save_runs_view(sweep.tracking_uri, exp_id, grid.name, list(grid.axes),
                   *((grid.search.metric, grid.search.mode) if grid.search else ()))
    preset_name = grid.preset.name if grid.preset else S.NO_PRESET
    parent = start_parent_run(
        sweep.tracking_uri, exp_id, f"sweep-{sweep.name}",
        tags={S.TAG_GRID: grid.name, **grid.tags, S.TAG_NUM_TRIALS: str(len(trials)),
              S.TAG_PRESET: preset_name, S.TAG_TUNE_PATH: sweep.exp_dir.uri},
        params={"grid": grid.path, "overrides": list(grid.overrides), "axes": grid.axes,
                "exclude": list(grid.exclude), "preset": preset_name})
    state = SweepState(grid_path=str(Path(opts.grid_path).resolve()), grid_name=grid.name,
                       preset=grid.preset.name if grid.preset else None, overrides=list(grid.overrides),
                       fingerprint=sweep_fingerprint(grid), trial_names=[t.name for t in trials],
                       tracking_uri=sweep.tracking_uri, experiment_id=exp_id, parent_run_id=parent,
                       node_cpus=here[0], node_gpus=here[1], node_memory=here[2], register_model=opts.register_model,
                       grid_source=grid.source, preset_path=str(Path(grid.preset.path).resolve()) if grid.preset else None,
                       preset_source=grid.preset.source if grid.preset else None)
    try:
        state.save(sweep.exp_dir)
    except BaseException as exc:
        _close_parent(sweep.tracking_uri, parent, "FAILED", exc)
        raise
    return state


def shared_settings(sweep: ResolvedSweep, state: SweepState) -> dict[str, Any]:
    """What every trial of the sweep is given (:data:`~actors.trial.SWEEP_KEY`): the grid's name, the tracking store,
    the experiment, the parent run and the registered model its global models join (None: none)."""
    return {"grid": sweep.grid.name, "tracking_uri": sweep.tracking_uri, "experiment_id": state.experiment_id,
            "parent_run_id": state.parent_run_id, "register_model": state.register_model}


def make_tuner(sweep: ResolvedSweep, state: SweepState, resources: list[TrialResources], opts: SweepOptions) -> tune.Tuner:
    """A new Tune experiment of the sweep's trials, or the resumed one restored."""
    if sweep.state is not None:
        return tune.Tuner.restore(sweep.exp_dir.path, _trainable(), resume_unfinished=True, resume_errored=True,
                                  restart_errored=False, storage_filesystem=sweep.storage.fs)
    trials = sweep.grid.trials()
    progress = SweepProgress(sweep.grid.name, [t.name for t in trials], [t.config.fl.rounds for t in trials], INDEX_KEY,
                             interval_s=opts.progress_interval_s, actors=[r.num_clients + 1 for r in resources])
    shared = shared_settings(sweep, state)
    planned = [PlannedTrial(t.config, res) for t, res in zip(trials, resources)]
    return _new_tuner(sweep.grid.name, [t.name for t in trials], [t.axes for t in trials], planned, shared, sweep.name,
                      sweep.storage, opts.max_concurrent, opts.max_failures,
                      [progress, NoRetryOnDeterministicErrors(), JsonLoggerCallback()],
                      opts.verbose)  # result.json: what Tune's ResultGrid reads back (CSV/TensorBoard only if asked)


def sweep_result(results, sweep: ResolvedSweep, state: SweepState, wall_s: float) -> SweepResult:
    """The outcome of a Tune run; closes the parent run with it (KILLED when Ctrl+C stopped trials)."""
    trials = sweep.grid.trials()
    errors = failure_lines(results, sweep.tracking_uri, state.experiment_id, state.parent_run_id)
    finished = sum(1 for r in results if r.error is None and _completed(r, trials))
    interrupted = finished + len(errors) < len(trials)  # Ctrl+C: Tune stops (and counts as terminated) running trials
    close_parent_run(sweep.tracking_uri, state.parent_run_id, "KILLED" if interrupted else ("FAILED" if errors else "FINISHED"))
    return SweepResult(sweep.grid, sweep.tracking_uri, state.experiment_id, state.parent_run_id, len(trials), errors,
                       wall_s, sweep.exp_dir.uri, interrupted, finished)


def run_sweep(grid_path: str | Path, *, tune_loggers: bool = False, **options: Any) -> SweepResult:
    """Run the grid (or, with ``resume``, continue its latest sweep or the sweep directory given); ``options``
    are :class:`SweepOptions`' fields.

    A resumed sweep reuses the stored overrides and preset unless new ones are given; the
    grid must still expand to the same trials (same fingerprint), else nothing runs.
    ``verbose``: Tune's own output level; ``console_verbose``: also the actors' and Ray's lines
    (:func:`console`); ``tune_loggers``: Tune's CSV/JSON/TensorBoard files per trial.
    """
    opts = SweepOptions(grid_path, **options)
    with console(opts.console_verbose, tune_loggers, opts.verbose):
        return _run_sweep(opts)


def _run_sweep(opts: SweepOptions) -> SweepResult:
    t0 = time.perf_counter()
    opts.check()
    sweep = resolve_sweep(opts)
    if sweep.state is None:
        sweep.name = claim_sweep_dir(sweep.storage, f"{sweep.grid.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    os.environ.setdefault("TUNE_MAX_PENDING_TRIALS_PG", "4")
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")  # a checkpoint per round is intended
    started = connect_ray(opts.address, opts.num_cpus, opts.object_store_memory or object_store_bytes(sweep.grid),
                          opts.console_verbose, opts.allow_unauthenticated_ray)
    state: SweepState | None = None  # once set, the parent run is RUNNING until sweep_result closes it
    try:
        here = (node_cpus(), node_gpus(), node_memory())
        resources = plan_trials(sweep, here)
        state = open_parent_run(sweep, here, opts)
        if sweep.grid.search is not None:
            from actors.search_sweep import search_sweep

            outcome = search_sweep(sweep, state, resources, opts, t0)
        else:
            results = make_tuner(sweep, state, resources, opts).fit()
            outcome = sweep_result(results, sweep, state, time.perf_counter() - t0)
        state = None
        return outcome
    except BaseException as exc:
        if state is not None:  # a sweep that fails to start (or run) leaves no RUNNING parent run
            _close_parent(sweep.tracking_uri, state.parent_run_id, "KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED", exc)
        elif sweep.state is None:
            _drop_if_empty(sweep.exp_dir)
        raise
    finally:
        if started:
            ray.shutdown()


def _close_parent(tracking_uri: str, run_id: str, status: str, exc: BaseException) -> None:
    from mlflow.tracking import MlflowClient

    try:
        client = MlflowClient(tracking_uri)
        client.set_tag(run_id, S.TAG_ERROR, f"{type(exc).__name__}: {str(exc).strip().splitlines()[0][:400] if str(exc).strip() else ''}")
        close_parent_run(tracking_uri, run_id, status)
    except Exception:  # noqa: BLE001 - the original error is what the user must see
        pass


def _drop_if_empty(path: Storage) -> None:
    """Remove a claimed sweep directory that never received a state file."""
    try:
        if path.remote:
            if not path.child(STATE_FILE).exists():
                path.fs.delete_dir(path.path)
        else:
            Path(path.path).rmdir()
    except (OSError, ValueError):
        pass


def _totals(res: TrialResources) -> str:
    text = f"{res.total_cpus:g} CPU"
    if res.total_gpus > 0:
        text += f", {res.total_gpus:.4g} GPU"
    return text + f", {res.total_memory / GiB:.1f} GiB"


def search_lines(grid: GridSpec, then_seeds: tuple[int, ...] | None = None) -> list[str]:
    """The dry run's account of a search: its dimensions, samples and scheduler, and the most trial rounds it runs."""
    spec = grid.search
    trials = grid.trials()
    most = sum(spec.trials_per_point(t.axes) * t.config.fl.rounds for t in trials)
    seeds = spec.then_seeds if then_seeds is None else then_seeds
    then = sum(t.config.fl.rounds for t in trials) * len(seeds)
    out = spec.describe()
    out += [f"  point [{t.index}] {t.name}: {spec.trials_per_point(t.axes)} trials of {t.config.fl.rounds} rounds over "
            f"{', '.join(d.key for d in spec.dims_for(t.axes)) or 'nothing'}" for t in trials]
    out.append(f"at most {most} trial rounds searching (a scheduler stops some trials earlier)"
               + (f", then {then} rerunning the best configurations with seeds {list(seeds)}" if seeds else ""))
    return out


def describe_dry_run(grid: GridSpec, cpus: list[float], gpus: list[float] | None = None,
                     memory: list[float] | None = None, check_data: bool = True) -> str:
    """The dry run's table: each trial, its bundles' CPUs, GPUs and memory, and how many such
    trials the nodes hold at once; then the object store a local Ray would get. With
    ``check_data``, first the data pre-flight (:func:`preflight`), which raises if a client lacks data."""
    if check_data:
        preflight(grid)
    trials = grid.trials()
    preset = f"preset '{grid.preset.name}' ({grid.preset.path})" if grid.preset else "no preset"
    nodes = f"CPUs {cpus}" + (f", GPUs {list(gpus)}" if gpus is not None and any(gpus) else "")
    nodes += f", memory [{', '.join(f'{m / GiB:.1f}' for m in memory)}] GiB" if memory is not None else ""
    lines = [f"grid '{grid.name}' ({grid.path}), {preset}: {len(trials)} trials on nodes with {nodes}",
             f"MLflow experiment '{grid.experiment}'; axes: " + ", ".join(f"{k} {v}" for k, v in grid.axes.items())]
    if grid.exclude:
        lines.append("excluded: " + "; ".join(", ".join(f"{k}={v}" for k, v in e.items()) for e in grid.exclude))
    for t, r in zip(trials, plan_resources(grid, cpus, gpus, memory)):
        c = t.config
        lines.append(f"  [{t.index:3d}] {t.name:<52} {c.model.backbone}/{c.model.preset} rounds={c.fl.rounds} "
                     f"points={c.data.num_points} actors={r['actors']:<3} client_cpus={r['client_cpus']:<5g} "
                     f"client_gpus={r['client_gpus']:<6g} client_mem={r['client_memory'] / GiB:.2f}GiB "
                     f"reserves {r['total_cpus']:g} CPU, {r['total_gpus']:.4g} GPU, {r['total_memory'] / GiB:.1f} GiB "
                     f"in {len(r['bundles']) - 1} bundles, clients train {r['fit_window']} at a time; "
                     f"{r['concurrent']} at once")
    if grid.search is not None:
        lines += search_lines(grid)
    store = object_store_bytes(grid)
    lines.append(f"object store of a local Ray: {store / MiB:.0f} MiB ({OBJECT_STORE_COPIES} copies x clients x "
                 f"model bytes of the largest trial; at least {DEFAULT_OBJECT_STORE / MiB:.0f} MiB, at most "
                 f"{OBJECT_STORE_RAM_SHARE:.0%} of RAM); memory is checked against nodes only with --address or a run")
    return "\n".join(lines)


__all__ = ["run_sweep", "SweepOptions", "SweepResult", "SweepState", "describe_dry_run", "plan_resources", "trial_plan",
           "copies_that_fit", "connect_ray", "find_sweep", "object_store_bytes", "ResourceError", "INDEX_KEY",
           "STATE_FILE", "Storage", "open_storage", "console", "preflight"]
