"""Zenoh configuration for nsres: the options every command shares, and configs built in code.

:func:`add_zenoh_args` adds ``--connect``, ``--listen``, ``--mode``, ``--cfg``,
``--zenoh-config`` and ``--router-timeout`` to a command, each with an ``NSRES_*``
environment variable.  :func:`zenoh_config_from_args` turns them into a ``zenoh.Config``:
the file, then the nsres defaults, the flags or variables, then ``--cfg``; multicast
scouting is always off.

The defaults, measured with eclipse-zenoh 1.10.2: shared memory off; reconnection retried
every 250 ms to 2 s; the largest message at least :data:`common.wire.MAX_PAYLOAD` (zenoh's
own limit is 1 GiB, ``transport/link/rx/max_message_size``; batches are 65535 bytes and
bigger messages are fragmented); in client mode, wait for the router forever instead of
failing at start, unless ``--router-timeout`` bounds the wait.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final

import zenoh

from common import wire

ENV_CONNECT: Final = "NSRES_CONNECT"
ENV_LISTEN: Final = "NSRES_LISTEN"
ENV_MODE: Final = "NSRES_MODE"
ENV_ZENOH_CONFIG: Final = "NSRES_ZENOH_CONFIG"
ENV_ROUTER_TIMEOUT: Final = "NSRES_ROUTER_TIMEOUT"

MODES: Final = ("peer", "client", "router")
"""Zenoh session modes."""

_PROTOCOLS: Final = frozenset(
    {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock"}
)
_IP_PROTOCOLS: Final = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_ENDPOINT_RE = re.compile(r"(?P<proto>[a-z0-9-]+)/(?P<addr>[^?#]+)(?P<meta>[?#].*)?")
_HOST_PORT_RE = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%a-z]+\]|[^:\[\]]+):(?P<port>\d{1,5})")


class ZenohArgsError(ValueError):
    """A zenoh command-line option or environment variable is invalid."""


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """Add --connect, --listen, --mode, --cfg and --zenoh-config to a command."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help=f"endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable; "
        f"env {ENV_CONNECT}, comma-separated)",
    )
    group.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help=f"endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; env {ENV_LISTEN})",
    )
    group.add_argument(
        "--mode",
        choices=list(MODES),
        default=None,
        help=f"zenoh session mode (env {ENV_MODE}; default peer)",
    )
    group.add_argument(
        "--cfg",
        metavar="KEY:JSON5",
        action="append",
        default=[],
        help="raw zenoh config override, e.g. "
        "transport/shared_memory/enabled:true (repeatable, applied last)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help=f"zenoh JSON5 config file used as the base (env {ENV_ZENOH_CONFIG})",
    )
    group.add_argument(
        "--router-timeout",
        metavar="SECONDS",
        default=None,
        help="give up at start when no --connect endpoint answers within SECONDS "
        f"(env {ENV_ROUTER_TIMEOUT}; default: keep waiting)",
    )


def check_endpoint(text: str, source: str, listen: bool = False) -> str:
    """Return ``text`` if it looks like a zenoh endpoint, else raise naming ``source``."""
    match = _ENDPOINT_RE.fullmatch(text.strip())
    problem = None
    if match is None or match["proto"] not in _PROTOCOLS:
        problem = f"expected PROTO/ADDRESS with PROTO in {', '.join(sorted(_PROTOCOLS))}"
    elif match["proto"] in _IP_PROTOCOLS:
        host_port = _HOST_PORT_RE.fullmatch(match["addr"])
        lowest = 0 if listen else 1
        if host_port is None or not lowest <= int(host_port["port"]) <= 65535:
            problem = f"expected {match['proto']}/HOST:PORT with PORT in {lowest}..65535"
    if problem:
        raise ZenohArgsError(f"{source} {text!r}: {problem}, e.g. tcp/192.168.1.10:7447")
    return text.strip()


def _endpoints(cli: list[str] | None, env: str, flag: str, listen: bool) -> list[str] | None:
    """The endpoints of flag (else of its variable env), each checked; an error names the
    variable when its value is what the flag holds (``env_defaults`` made it the default)."""
    from_env = [e for e in os.environ.get(env, "").split(",") if e.strip()]
    if cli and cli != from_env:
        return [check_endpoint(e, flag, listen) for e in cli]
    if not from_env:
        return None
    return [check_endpoint(e, env, listen) for e in from_env]


def _insert_json5(conf: zenoh.Config, key: str, text: str, source: str) -> None:
    try:
        conf.insert_json5(key, text)
    except zenoh.ZError as exc:
        raise ZenohArgsError(f"{source}: zenoh rejected {key}={text}: {exc}") from None


def _insert(conf: zenoh.Config, key: str, value: Any, source: str) -> None:
    _insert_json5(conf, key, json.dumps(value), source)


def _base_config(args: argparse.Namespace) -> zenoh.Config:
    path = getattr(args, "zenoh_config", None) or os.environ.get(ENV_ZENOH_CONFIG)
    return _from_file(path, "--zenoh-config")


def _from_file(path: str | os.PathLike[str] | None, source: str) -> zenoh.Config:
    if not path:
        return zenoh.Config()
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohArgsError(f"{source} {str(path)!r}: {exc}") from None


def _mode(args: argparse.Namespace, conf: zenoh.Config) -> str:
    mode = getattr(args, "mode", None) or os.environ.get(ENV_MODE)
    if mode is None:
        return config_mode(conf)
    if mode not in MODES:
        raise ZenohArgsError(f"{ENV_MODE} {mode!r}: expected peer, client or router")
    return mode


PEER_LISTEN = "tcp/127.0.0.1:0"
"""Where a peer listens unless told otherwise: loopback, on a port the system picks."""


def _apply_defaults(conf: zenoh.Config, mode: str) -> None:
    _insert(conf, "transport/shared_memory/enabled", False, "defaults")
    _insert(
        conf,
        "connect/retry",
        {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2},
        "defaults",
    )
    if int(json.loads(conf.get_json("transport/link/rx/max_message_size"))) < wire.MAX_PAYLOAD:
        _insert(conf, "transport/link/rx/max_message_size", wire.MAX_PAYLOAD, "defaults")
    if mode == "client":  # wait for the router forever instead of failing at start
        _insert(conf, "connect/timeout_ms", -1, "defaults")
        _insert(conf, "connect/exit_on_failure", False, "defaults")


def _router_timeout(args: argparse.Namespace) -> float | None:
    """--router-timeout (or its env variable) in seconds, None for "keep waiting"."""
    flag = getattr(args, "router_timeout", None)
    value = flag if flag is not None else os.environ.get(ENV_ROUTER_TIMEOUT)
    if value is None or value == "":
        return None
    source = "--router-timeout" if flag is not None else ENV_ROUTER_TIMEOUT
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not 0.0 < seconds < 1e9:  # also rejects nan and inf
        raise ZenohArgsError(f"{source} {value!r}: expected a number of seconds > 0")
    return seconds


def limit_rx(conf: zenoh.Config, nbytes: int) -> int:
    """Make the session drop any message above nbytes before reassembling it; the limit set.

    A service that never receives large messages (the master takes results and claims, the
    archive queries of at most MAX_ARRAYS_PAYLOAD) so never holds a forged huge one.
    """
    key = "transport/link/rx/max_message_size"
    limit = min(int(json.loads(conf.get_json(key))), max(int(nbytes), 2**16))
    _insert(conf, key, limit, "limit_rx")
    return limit


def give_up_after(conf: zenoh.Config, seconds: float) -> None:
    """Zenoh's own connect timeout: opening fails (NoRouterError) if no endpoint answers."""
    _insert(conf, "connect/timeout_ms", max(1, round(1000 * seconds)), "--router-timeout")
    _insert(conf, "connect/exit_on_failure", True, "--router-timeout")


def _apply_cfg(conf: zenoh.Config, items: Iterable[str]) -> None:
    for item in items:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ZenohArgsError(f"--cfg {item!r}: expected KEY:JSON5VALUE")
        _insert_json5(conf, key, value, f"--cfg {item!r}")


def _configure(
    conf: zenoh.Config, mode: str, connect: list[str] | None, listen: list[str] | None
) -> None:
    """Mode, the nsres defaults for it, then the endpoints (None keeps the config's own).

    A peer that is told nowhere to listen listens on loopback only (zenoh's own default
    is every interface), as the router does: reaching beyond this machine takes --listen.
    """
    _insert(conf, "mode", mode, "--mode")
    _apply_defaults(conf, mode)
    if connect is not None:
        _insert(conf, "connect/endpoints", connect, "--connect")
    if listen is not None:
        _insert(conf, "listen/endpoints", listen, "--listen")
    elif mode == "peer" and listen_endpoints(conf) is None:
        _insert(conf, "listen/endpoints", [PEER_LISTEN], "defaults")


def _no_multicast(conf: zenoh.Config) -> zenoh.Config:
    _insert(conf, "scouting/multicast/enabled", False, "defaults")  # always: no surprises
    return conf


def zenoh_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """Build the zenoh Config: file, then nsres defaults, flags/env, --cfg; multicast off."""
    conf = _base_config(args)
    mode = _mode(args, conf)
    connect = _endpoints(getattr(args, "connect", None), ENV_CONNECT, "--connect", False)
    listen = _endpoints(getattr(args, "listen", None), ENV_LISTEN, "--listen", True)
    _configure(conf, mode, connect, listen)
    timeout = _router_timeout(args)
    if timeout is not None:
        give_up_after(conf, timeout)
    _apply_cfg(conf, getattr(args, "cfg", None) or [])
    return _no_multicast(conf)


def zenoh_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    *,
    base: str | os.PathLike[str] | None = None,
    settings: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A config built in code the way a command builds its own, reading no flag or variable.

    The ``base`` JSON5 file (if any), the nsres defaults for ``mode``, the endpoints (none
    given: the file's own), then ``settings`` such as ``{"connect/timeout_ms": 2000}``;
    multicast scouting off.  For routers started in-process, benchmarks and tests.
    """
    if mode not in MODES:
        raise ZenohArgsError(f"mode {mode!r}: expected {', '.join(MODES)}")
    conf = _from_file(base, "base config")
    connect_to = [check_endpoint(e, "connect") for e in connect] or None
    listen_on = [check_endpoint(e, "listen", listen=True) for e in listen] or None
    _configure(conf, mode, connect_to, listen_on)
    for key, value in (settings or {}).items():
        _insert(conf, key, value, "settings")
    return _no_multicast(conf)


def set_listen(conf: zenoh.Config, endpoints: Sequence[str]) -> None:
    """Listen on exactly these endpoints (none: nowhere), whatever flags, files or --cfg said."""
    _insert(conf, "listen/endpoints", list(endpoints), "listen")


def listen_endpoints(conf: zenoh.Config) -> list[str] | None:
    """The endpoints a config sets explicitly, or None if it keeps zenoh's default."""
    if conf.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints"):
        return None  # zenoh's own default for routers is every interface (tcp/[::]:7447)
    raw = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(raw, dict):  # per-mode form {router: [...], peer: [...]}
        raw = raw.get(config_mode(conf), [])
    return [str(e) for e in raw]


def config_mode(conf: zenoh.Config) -> str:
    """The session mode a config asks for (zenoh's default: peer)."""
    return str(json.loads(conf.get_json("mode")) or "peer")


def connect_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints a config connects to (plain strings)."""
    raw = json.loads(conf.get_json("connect/endpoints"))
    if isinstance(raw, dict):  # per-mode form {router: [...], peer: [...], client: [...]}
        raw = raw.get(config_mode(conf), [])
    return [str(e) for e in raw]
