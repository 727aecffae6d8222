"""Zenoh plumbing for nsres: command-line options, sessions and role clients.

The algorithm never sees zenoh: services hold a role client (:class:`MasterBus`,
:class:`WorkerBus`, :class:`ArchiveBus`; :class:`ObserverBus` for tools that only look) and
call domain verbs on it, such as ``publish_job``, ``claim`` or ``query_novelty``.  All key
expressions and messages come from :mod:`common.wire`.  No module outside this package opens
a zenoh session or builds a zenoh config by hand: :func:`zenoh_config_from_args` serves the
command line, :func:`zenoh_config` code and tests.

- :mod:`common.bus.config`: the ``--connect``/``--listen`` options and the zenoh configs;
- :mod:`common.bus.session`: opening sessions (waiting for the router, watching links);
- :mod:`common.bus.base`: what the role clients share (threads, bad input, queries, serving);
- :mod:`common.bus.roles`: the role clients and their verbs.

Every public name is importable from ``common.bus`` itself.
"""

from common.bus.base import (
    BACKLOG,
    BACKLOG_BYTES,
    CHANNEL_CAPACITY,
    DEFAULT_DEADLINE,
    LOG_EVERY,
    MAX_DEADLINE,
    PER_SENDER,
    query_deadline,
)
from common.bus.config import (
    ENV_CONNECT,
    ENV_LISTEN,
    ENV_MODE,
    ENV_ROUTER_TIMEOUT,
    ENV_ZENOH_CONFIG,
    MODES,
    ZenohArgsError,
    add_zenoh_args,
    check_endpoint,
    config_mode,
    connect_endpoints,
    give_up_after,
    limit_rx,
    listen_endpoints,
    set_listen,
    zenoh_config,
    zenoh_config_from_args,
)
from common.bus.roles import (
    ARCHIVE_TIMEOUT,
    MAX_ARRAYS_PAYLOAD,
    NOVELTY_DEADLINE,
    QUERY_TIMEOUT,
    Alive,
    ArchiveBus,
    MasterBus,
    ObserverBus,
    Offers,
    UnreadableRuns,
    WorkerBus,
    find_runs,
    says_done,
)
from common.bus.session import (
    WAIT_LOG_PERIOD,
    BusError,
    ConnectError,
    LinkWatch,
    NoRouterError,
    open_bounded,
    open_router,
    open_session,
)

__all__ = [
    "ARCHIVE_TIMEOUT",
    "BACKLOG",
    "BACKLOG_BYTES",
    "CHANNEL_CAPACITY",
    "DEFAULT_DEADLINE",
    "ENV_CONNECT",
    "ENV_LISTEN",
    "ENV_MODE",
    "ENV_ROUTER_TIMEOUT",
    "ENV_ZENOH_CONFIG",
    "LOG_EVERY",
    "MAX_ARRAYS_PAYLOAD",
    "MAX_DEADLINE",
    "MODES",
    "NOVELTY_DEADLINE",
    "PER_SENDER",
    "QUERY_TIMEOUT",
    "WAIT_LOG_PERIOD",
    "Alive",
    "ArchiveBus",
    "BusError",
    "ConnectError",
    "LinkWatch",
    "MasterBus",
    "NoRouterError",
    "ObserverBus",
    "Offers",
    "UnreadableRuns",
    "WorkerBus",
    "ZenohArgsError",
    "add_zenoh_args",
    "check_endpoint",
    "config_mode",
    "connect_endpoints",
    "find_runs",
    "give_up_after",
    "limit_rx",
    "listen_endpoints",
    "open_bounded",
    "open_router",
    "open_session",
    "query_deadline",
    "says_done",
    "set_listen",
    "zenoh_config",
    "zenoh_config_from_args",
]
