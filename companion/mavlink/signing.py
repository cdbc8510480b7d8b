"""MAVLink 2 message signing for both ends of the link (service and SITL), over pymavlink's codec.

Key file (``--signing-key FILE``; the key itself never goes on the command line, where ``ps`` and
shell histories would show it): either exactly 64 hexadecimal characters (the 32-byte secret, as
``mavlink_signing`` tools print it), or any other text, a passphrase, whose SHA-256 digest is the
secret -- the same derivation as MAVProxy's ``signing setup PASSPHRASE``, so a vehicle set up from
MAVProxy with a passphrase talks to the service with the same passphrase in the file. Surrounding
whitespace (a trailing newline) is ignored. Keep the file ``chmod 600``.

What a keyed endpoint does (mavlink.io "Message Signing"; pymavlink ``MAVLink.signing``):

- every frame it sends is signed (``sign_outgoing``): link id ``link_id``, a 48-bit timestamp in
  10 us units since 2015-01-01 00:00 UTC, starting from the wall clock at start-up and growing by
  one per frame;
- an incoming frame is accepted only with a valid signature; unsigned frames (and MAVLink 1
  frames, which cannot be signed) are refused and counted by message id (``allow_unsigned`` may
  name message ids to let through unsigned, empty by default);
- replay: per stream (link id, system id, component id) the timestamp must grow; a stream seen for
  the first time must not be more than 60 s behind the newest timestamp this endpoint knows (its
  own start time, or a newer one received), so a frame captured earlier and sent again is refused.

Why not pymavlink's own ``MAVLink.check_signature``: it records the stream timestamp *before*
checking the signature, so one forged frame with a timestamp far in the future (no key needed)
blocks every genuine frame of that stream afterwards; and each parser has its own stream table,
so per-peer parsers (the SITL has one per UDP peer) would accept a replay sent from a new source
port. :class:`LinkSigning` checks the signature first (constant-time compare), then the timestamp,
in one table shared by every parser of the endpoint. It replaces the bound method on the parser
instances it sets up (``setup_parser``), so pymavlink's ``decode`` is otherwise unchanged: a
refused frame comes out of ``parse_buffer`` (robust parsing) as ``BAD_DATA`` with reason
"Invalid signature".
"""

from __future__ import annotations

import hashlib
import hmac
import re
import struct
import time
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocols.errors import FieldError

EPOCH_2015_UNIX = 1420070400  # 2015-01-01 00:00:00 UTC
TICKS_PER_S = 100_000  # signing timestamps count 10 us
NEW_STREAM_MAX_AGE_TICKS = 60 * TICKS_PER_S  # a new stream may be at most 1 minute behind (spec, pymavlink)
_HEX64 = re.compile(r"[0-9a-fA-F]{64}")


def key_from_text(text: str, field_name: str = "signing-key") -> bytes:
    """32-byte secret from a key file's text: 64 hex chars, else SHA-256 of the passphrase."""
    s = text.strip()
    if not s:
        raise FieldError(field_name, "the key file is empty (64 hex characters or a passphrase)")
    if _HEX64.fullmatch(s):
        return bytes.fromhex(s)
    return hashlib.sha256(s.encode("utf-8")).digest()


def load_key(path: str | Path, field_name: str = "signing-key") -> bytes:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FieldError(field_name, f"cannot read key file {str(path)!r}: {exc}") from None
    return key_from_text(text, field_name)


def timestamp_at(unix_s: float) -> int:
    """Signing timestamp (10 us since 2015-01-01 UTC) of a Unix time."""
    return max(0, int((unix_s - EPOCH_2015_UNIX) * TICKS_PER_S))


@dataclass
class SigningCounters:
    good: int = 0  # frames with a valid, fresh signature
    bad_signature: int = 0  # signed with another key, or altered
    replayed: int = 0  # valid signature, old timestamp
    unsigned: int = 0  # no signature (or MAVLink 1)
    refused_by_msgid: dict = field(default_factory=dict)  # msgid -> refused frames (any reason)

    @property
    def refused(self) -> int:
        return self.bad_signature + self.replayed + self.unsigned

    def as_dict(self) -> dict[str, Any]:
        return {
            "good": self.good,
            "bad_signature": self.bad_signature,
            "replayed": self.replayed,
            "unsigned": self.unsigned,
            "refused": self.refused,
            "refused_by_msgid": dict(self.refused_by_msgid),
        }


class LinkSigning:
    """Signing state of one endpoint, shared by its sender and all its parsers.

    key : 32 bytes. link_id : 0..255, our outgoing link id. now_unix : wall clock at start-up
    (injected; the edge passes ``time.time()``), the initial timestamp.
    """

    def __init__(
        self,
        key: bytes,
        *,
        link_id: int = 0,
        now_unix: float | None = None,
        allow_unsigned: frozenset[int] = frozenset(),
    ):
        if len(key) != 32:
            raise FieldError("signing-key", f"the secret must be 32 bytes, got {len(key)}")
        self.key = bytes(key)
        self.link_id = int(link_id) & 0xFF
        self.timestamp = timestamp_at(time.time() if now_unix is None else now_unix)
        self.allow_unsigned = frozenset(allow_unsigned)
        self.streams: dict[tuple[int, int, int], int] = {}
        self.counters = SigningCounters()
        self._pending_refusal: str | None = None  # why check_signature refused the frame being decoded

    def setup_sender(self, mav: Any) -> None:
        """Sign everything ``mav`` packs from now on."""
        mav.signing.secret_key = self.key
        mav.signing.link_id = self.link_id
        mav.signing.timestamp = max(mav.signing.timestamp, self.timestamp)
        mav.signing.sign_outgoing = True

    def setup_parser(self, mav: Any) -> None:
        """Make ``mav.parse_buffer`` accept only frames signed with our key, fresh."""
        mav.signing.secret_key = self.key
        mav.signing.sign_outgoing = False
        mav.signing.allow_unsigned_callback = self._allow_unsigned
        mav.check_signature = types.MethodType(self._check_signature, mav)

    def _check_signature(self, mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        c = self.counters
        self._pending_refusal = "bad"
        if len(msgbuf) < 13 + 12:
            c.bad_signature += 1
            return False
        expected = hashlib.sha256(self.key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            c.bad_signature += 1
            return False
        link_id = msgbuf[-13]
        lo, hi = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        ts = lo | (hi << 32)
        key = (int(link_id), int(src_system), int(src_component))
        last = self.streams.get(key)
        if (last is not None and ts <= last) or (last is None and ts + NEW_STREAM_MAX_AGE_TICKS < self.timestamp):
            c.replayed += 1
            self._pending_refusal = "replay"
            return False
        self.streams[key] = ts
        self.timestamp = max(self.timestamp, ts)
        c.good += 1
        self._pending_refusal = None
        return True

    def _allow_unsigned(self, mav: Any, msgid: int) -> bool:
        # pymavlink calls this for unsigned frames and for frames whose signature we refused
        reason, self._pending_refusal = self._pending_refusal or "unsigned", None
        if reason == "unsigned" and msgid in self.allow_unsigned:
            return True
        if reason == "unsigned":
            self.counters.unsigned += 1
        self.counters.refused_by_msgid[msgid] = self.counters.refused_by_msgid.get(msgid, 0) + 1
        return False


def is_signature_refusal(msg: Any) -> bool:
    """A BAD_DATA from ``parse_buffer`` that is a refused signature (not a damaged frame)."""
    return msg.get_type() == "BAD_DATA" and "signature" in str(getattr(msg, "reason", ""))
