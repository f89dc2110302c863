"""A local Ray that stays on this machine, with Ray's token authentication on.

Ray 2.60 rewrites a node address of ``127.0.0.1`` (``ray.init(_node_ip_address=...)``,
``ray start --node-ip-address``) to the machine's LAN address (``services.resolve_ip_for_localhost``),
and its servers then listen on every interface. Only with Ray's cluster switch off
(``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``: ``ray_constants.ENABLE_RAY_CLUSTER``) is the node address
loopback, and then the GCS, the raylet, the agents and the workers listen on 127.0.0.1 only
(docs/ARCHITECTURE.md, "Local means local"). :func:`init_local_ray` starts a local Ray that way.

Token authentication is what guards a Ray whose ports others can reach (an unauthenticated Ray
runs anyone's code: CVE-2023-48022). A new local Ray turns it on unless ``RAY_AUTH_MODE`` says
otherwise; fedrsu never turns it off, and refuses to start a local Ray without it unless asked to
(``--allow-unauthenticated-ray``).
"""
from __future__ import annotations

import os
from contextlib import contextmanager, nullcontext
from typing import Any, Iterator

import ray
import ray._private.node
import ray._private.parameter
import ray._private.ray_constants as ray_constants

from fedrsu.config import ConfigError

LOOPBACK = "127.0.0.1"
CLUSTER_SWITCH_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # "0": Ray's node address is loopback (ENABLE_RAY_CLUSTER)
AUTH_MODE_ENV = "RAY_AUTH_MODE"
ALLOW_OPTION = "--allow-unauthenticated-ray"


def loopback_env() -> dict[str, str]:
    """The environment that keeps a ``ray start`` (or a process that starts Ray) on loopback."""
    return {CLUSTER_SWITCH_ENV: "0"}


def check_local_auth(allow_unauthenticated: bool = False) -> None:
    """Refuse (before anything starts) a local Ray that ``RAY_AUTH_MODE`` would start without token authentication."""
    mode = os.environ.get(AUTH_MODE_ENV)
    if mode is None or mode.strip().lower() == "token" or allow_unauthenticated:
        return
    raise ConfigError(ALLOW_OPTION, f"{AUTH_MODE_ENV}={mode} would start the local Ray without token authentication: "
                                    "anyone who reaches its ports could run code here (CVE-2023-48022); unset "
                                    f"{AUTH_MODE_ENV} (or set it to token), or pass {ALLOW_OPTION} to run anyway")


def token_auth_on() -> bool:
    """Whether this process's Ray uses token authentication (the mode in effect, as Ray resolved it)."""
    from ray._private.authentication.authentication_utils import is_token_auth_enabled

    return is_token_auth_enabled()


@contextmanager
def _loopback_node() -> Iterator[None]:
    """Ray's cluster switch off while a local Ray starts: its node address and its servers are loopback (the
    processes it starts inherit the environment; this process has read the constant already, so it is set too)."""
    saved_env, saved_flag = os.environ.get(CLUSTER_SWITCH_ENV), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[CLUSTER_SWITCH_ENV] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved_flag
        if saved_env is None:
            os.environ.pop(CLUSTER_SWITCH_ENV, None)
        else:
            os.environ[CLUSTER_SWITCH_ENV] = saved_env


@contextmanager
def _ray_params(**fields: Any) -> Iterator[None]:
    """Every ``RayParams`` made in the block gets ``fields`` (attributes ``ray.init`` takes no argument for)."""
    params_cls = ray._private.parameter.RayParams
    original = params_cls.__init__

    def init(self, *args: Any, **kw: Any) -> None:
        original(self, *args, **kw)
        for key, value in fields.items():
            setattr(self, key, value)

    params_cls.__init__ = init
    try:
        yield
    finally:
        params_cls.__init__ = original


def _lean_fields(log_monitor: bool) -> dict[str, Any]:
    """The head node ``ray.init`` starts runs no autoscaler monitor (nothing autoscales a one-machine Ray) and,
    unless ``log_monitor``, no log monitor (with ``log_to_driver=False`` nobody reads what it forwards). Each is
    a Python process that imports Ray while the workers start: about 1 CPU second apiece (``bench/startup.py``)."""
    return {"no_monitor": True, **({} if log_monitor else {"include_log_monitor": False})}


# The dashboard agent's HTTP port. Ray's default is a fixed 52365: while another Ray on the machine holds it,
# the agent retries for 3.4 s (http_server_agent: 6 tries, backoff) before it gives up on HTTP, and the raylet
# (hence ray.init) waits for it. Port 0 lets the agent bind a free port at once (it publishes the port it got).
AGENT_HTTP_PORT = 0


@contextmanager
def _without_api_server() -> Iterator[None]:
    """The head node starts no API server (Ray's ``dashboard.py`` head). With ``include_dashboard=False`` it loads
    only its usage-stats module, and ``ray.init`` waits for it to come up (about 2 s on 2 busy cores) before it
    starts the raylet; it holds about 120 MB. A Ray for one run in this process needs neither the dashboard nor
    the state or job APIs it serves."""
    node_cls = ray._private.node.Node
    original = node_cls.start_api_server

    def start_api_server(self, *, include_dashboard: Any, raise_on_failure: bool) -> None:
        self._webui_url = ""  # what Ray records for a head without a dashboard

    node_cls.start_api_server = start_api_server
    try:
        yield
    finally:
        node_cls.start_api_server = original


def init_local_ray(allow_unauthenticated: bool = False, lean: bool = False,
                   preload_modules: tuple[str, ...] = (), api_server: bool | None = None, prestart: bool = True,
                   **kwargs: Any) -> None:
    """``ray.init`` of a new local Ray (``kwargs``: num_cpus, object_store_memory, ...) on 127.0.0.1, with token
    authentication on (else :class:`ConfigError`, exit 2, unless ``allow_unauthenticated``). The dashboard agent
    binds a free HTTP port (:data:`AGENT_HTTP_PORT`).

    ``lean``: no autoscaler monitor, no log monitor when ``log_to_driver`` is False, and no API server when
    ``include_dashboard`` is False (a Ray for one run in this process: ``actors.launch.local_server``; a sweep's
    Ray keeps all three). ``api_server``: whether the API server starts (default: unless lean without the
    dashboard; False needs ``include_dashboard=False``: :func:`_without_api_server`). ``prestart=False``: the raylet
    starts no idle workers when this driver connects (``prestart_worker_first_driver``); each actor's worker starts
    when the actor is placed. ``preload_modules``: modules every worker imports when Ray starts it, before it is
    given work (the raylet's ``preload_python_modules``; the workers Ray prestarts import them while this process
    waits for Ray)."""
    check_local_auth(allow_unauthenticated)
    if api_server is None:
        api_server = not (lean and kwargs.get("include_dashboard") is False)
    if not api_server and kwargs.get("include_dashboard") is not False:
        raise ValueError("init_local_ray(api_server=False) needs include_dashboard=False: the dashboard is the API server")
    system = dict(kwargs.pop("_system_config", {}))
    if preload_modules:
        system["preload_python_modules"] = list(preload_modules)
    if not prestart:
        system["prestart_worker_first_driver"] = False
    if system:
        kwargs["_system_config"] = system
    fields = {"dashboard_agent_listen_port": AGENT_HTTP_PORT,
              **(_lean_fields(kwargs.get("log_to_driver", True) is not False) if lean else {})}
    with _loopback_node(), _ray_params(**fields), (nullcontext() if api_server else _without_api_server()):
        ray.init(address="local", _node_ip_address=LOOPBACK, **kwargs)
    if not token_auth_on() and not allow_unauthenticated:  # not what RAY_AUTH_MODE promised: stop it at once
        ray.shutdown()
        raise ConfigError(ALLOW_OPTION, "the local Ray started without token authentication; unset "
                                        f"{AUTH_MODE_ENV}, or pass {ALLOW_OPTION} to run anyway")


__all__ = ["init_local_ray", "check_local_auth", "token_auth_on", "loopback_env", "LOOPBACK", "ALLOW_OPTION"]
