"""Key expressions ``facecast/<session>/<player>/frame|profile|online`` and the ids inside them.

The player id of a message is always taken from its key (which the router can police per
player), never from its payload.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from .limits import MAX_ID_LEN, ProtocolError

ROOT = "facecast"
KINDS = ("frame", "profile", "online")

# Letters, digits, '_' and '-' only: no zenoh wildcard or separator ('*', '$', '/', '?', '#', '@')
# can get into a key through an id.
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a safe session, player or avatar id, else raise ProtocolError("id")."""
    if not isinstance(value, str) or not value:
        raise ProtocolError("id", f"{what} must be a non-empty string, got {value!r}")
    if len(value) > MAX_ID_LEN:
        raise ProtocolError("id", f"{what} is longer than {MAX_ID_LEN} characters")
    if _ID.fullmatch(value) is None:
        raise ProtocolError("id", f"{what} {value!r} may use only letters, digits, '_' and '-' "
                                  "and must start with a letter or digit")
    return value


def key(session: str, player: str, kind: str) -> str:
    """The key expression of one player's ``kind`` ("frame", "profile" or "online")."""
    if kind not in KINDS:
        raise ProtocolError("key", f"kind must be one of {KINDS}, got {kind!r}")
    return f"{ROOT}/{validate_id(session, 'session')}/{validate_id(player, 'player')}/{kind}"


def frame_key(session: str, player: str) -> str:
    return key(session, player, "frame")


def profile_key(session: str, player: str) -> str:
    return key(session, player, "profile")


def online_key(session: str, player: str) -> str:
    return key(session, player, "online")


def pattern(session: str, kind: str, player: str | None = None) -> str:
    """Subscription pattern for ``kind`` of one player, or of every player (``*``) when None."""
    if kind not in KINDS:
        raise ProtocolError("key", f"kind must be one of {KINDS}, got {kind!r}")
    who = "*" if player is None else validate_id(player, "player")
    return f"{ROOT}/{validate_id(session, 'session')}/{who}/{kind}"


class KeyParts(NamedTuple):
    session: str
    player: str
    kind: str


def parse_key(key_expr: str) -> KeyParts:
    """Split a concrete key into (session, player, kind); raise ProtocolError("key") if malformed."""
    if not isinstance(key_expr, str) or len(key_expr) > 3 * MAX_ID_LEN + 32:
        raise ProtocolError("key", "key expression is not a string of sensible length")
    parts = key_expr.split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[3] not in KINDS:
        raise ProtocolError("key", f"{key_expr!r} is not {ROOT}/<session>/<player>/<kind>")
    try:
        session = validate_id(parts[1], "session")
        player = validate_id(parts[2], "player")
    except ProtocolError as exc:
        raise ProtocolError("key", exc.detail) from None
    return KeyParts(session, player, parts[3])
