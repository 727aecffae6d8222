"""One line per message, for ``nsres spy`` and the zenoh CLI's ``msgpack`` decoder."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from common.algorithm.tasks import Task
from common.wire.arrays import _unpack, digest
from common.wire.keys import _ID_RE, parse_key
from common.wire.messages import Message, _codecs, decode
from common.wire.schema import WireError


def _is_packed(value: object) -> bool:
    return isinstance(value, dict) and {"dtype", "shape", "data"} <= set(value)


def _summary(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype}{list(value.shape)}#{digest(value)}"
    if _is_packed(value):
        arr, size = _unpack(value, "array"), len(value["data"])
        return f"{arr.dtype}{list(arr.shape)}#{digest(arr)}({size}B)"
    if isinstance(value, Task):
        return f"({value.task_id},{value.noise_index},{value.sign:+d},{value.episode_seed})"
    if isinstance(value, tuple):
        if len(value) > 4:
            return f"[{len(value)} items: {_summary(value[0])}, ...]"
        return "[" + ", ".join(map(_summary, value)) + "]"
    if isinstance(value, Mapping):
        blob = msgpack.packb(value, use_bin_type=True)
        return f"{{{len(value)} keys}}#{hashlib.blake2b(blob, digest_size=4).hexdigest()}"
    if isinstance(value, float):
        return f"{value:.10g}"
    if isinstance(value, str) and not _ID_RE.fullmatch(value):
        return repr(value)
    return str(value)


def describe(msg: Message) -> str:
    """One readable line: type and fields, arrays as dtype[shape]#digest."""
    fields = " ".join(f"{name}={_summary(getattr(msg, name))}" for name, _ in _codecs(type(msg)))
    return f"{msg.TYPE} {fields}"


def describe_payload(payload: bytes) -> str:
    """Like :func:`describe` on raw bytes, but never raises: a bad payload says why."""
    try:
        return describe(decode(payload))
    except WireError as exc:
        return f"<rejected: {exc}>"


def foreign_note(key: object, msg: Message) -> str:
    """``  (foreign: message is for run X)`` if the nsres key names another run than msg's,
    else empty (for a key that is no nsres key too)."""
    try:
        run = parse_key(key).run
    except WireError:
        return ""
    return "" if run == msg.run else f"  (foreign: message is for run {msg.run})"


def zenoh_cli_decoder(key: object, value: bytes) -> str:
    """Decoder for zenoh-cli (entry point group ``zenoh_cli.codecs.decoders``).

    zenoh-cli 0.7.0 calls ``decoder(sample.key_expr, sample.payload.to_bytes())``: the key is
    a ``zenoh.KeyExpr``, not a str.  A bad payload prints ``<rejected: ...>``, a message for
    another run than its key's is flagged as the spy flags it.
    """
    try:
        msg = decode(value)
    except WireError as exc:
        return f"<rejected: {exc}>"
    return describe(msg) + foreign_note(key, msg)
