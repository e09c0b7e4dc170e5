"""MAVLink 2 message signing for our endpoints (the vehicle stub, the BS, the proxy's egress): the key file, and a
policy that counts what it rejects.

A key file holds the 32-byte secret key as 32 raw bytes or 64 hex digits, or else a passphrase (one line), hashed
with SHA-256 as MAVProxy's ``signing key PASSPHRASE`` (and ``signing setup``) does, so one passphrase serves
MAVProxy and us. The key is never printed, logged or written anywhere; errors name the file, not its content.

Signatures are checked by pymavlink (SHA-256 over key + frame, 48-bit timestamps that must increase per
(link id, system, component) stream): a replayed frame fails like a forged one. With signing on, unsigned frames
are rejected except RADIO_STATUS, which radios inject unsigned (ArduPilot's rule).
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

from .frames import CC_MESSAGE_IDS
from .frames import mavlink2 as m

KEY_LEN = 32
EPOCH_2015 = 1420070400        # signing timestamps count 10 µs units since 2015-01-01
ALLOWED_UNSIGNED = (m.MAVLINK_MSG_ID_RADIO_STATUS,)


class SigningKeyError(ValueError):
    """A key file that cannot be read or holds no key (the message never contains the key)."""


def load_key(path: str | Path) -> bytes:
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise SigningKeyError(f"cannot read signing key {path}: {e.strerror}") from None
    if len(raw) == KEY_LEN:
        return raw
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SigningKeyError(f"signing key {path}: expected 32 raw bytes, 64 hex digits or a passphrase") from None
    if not text or "\n" in text:
        raise SigningKeyError(f"signing key {path}: expected 32 raw bytes, 64 hex digits or a one-line passphrase")
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def signing_timestamp(wall: float | None = None) -> int:
    return int(((time.time() if wall is None else wall) - EPOCH_2015) * 100000)


class Signing:
    """Signs what ``mav`` sends and checks what it parses; counts rejects, C&C separately.

    ``require`` False accepts unsigned frames (a GCS that signs its commands but reads any telemetry)."""

    def __init__(self, key: bytes, link_id: int = 0, require: bool = True):
        if len(key) != KEY_LEN:
            raise SigningKeyError("signing key: expected 32 bytes")
        self._key = key
        self.link_id = link_id
        self.require = require
        self.mav = None
        self.rejected = {"unsigned": 0, "bad_signature": 0}
        self.cc_rejected = {"unsigned": 0, "bad_signature": 0}
        self._badsig_seen = 0

    def __repr__(self) -> str:
        return f"Signing(link_id={self.link_id}, require={self.require})"   # never the key

    def attach(self, mav) -> None:
        """Set up a pymavlink ``MAVLink`` object (or anything with a ``.mav``) to sign and check."""
        mav = getattr(mav, "mav", mav)
        s = mav.signing
        s.secret_key = self._key
        s.sign_outgoing = True
        s.link_id = self.link_id
        s.timestamp = signing_timestamp()
        s.allow_unsigned_callback = self._allow
        self.mav = mav

    def _allow(self, mav, msgid: int) -> bool:
        # pymavlink calls this for unsigned frames and for frames whose signature failed (after counting it).
        bad = mav.signing.badsig_count > self._badsig_seen
        self._badsig_seen = mav.signing.badsig_count
        if msgid in ALLOWED_UNSIGNED or (not self.require and not bad):
            return True
        kind = "bad_signature" if bad else "unsigned"
        self.rejected[kind] += 1
        if msgid in CC_MESSAGE_IDS:
            self.cc_rejected[kind] += 1
        return False

    def counts(self) -> dict:
        s = self.mav.signing if self.mav is not None else None
        return {"signing": True, "signed_accepted": s.goodsig_count if s else 0,
                "rejected_unsigned": self.rejected["unsigned"],
                "rejected_bad_signature": self.rejected["bad_signature"],
                "cc_rejected_unsigned": self.cc_rejected["unsigned"],
                "cc_rejected_bad_signature": self.cc_rejected["bad_signature"]}
