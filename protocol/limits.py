"""Hard bounds on everything that comes off the wire; the decoder checks each one before trusting data."""

WIRE_VERSION = 1
"""Version of the Frame and Profile wire formats; a message of another version is rejected."""

PROFILE_SCHEMA = 2
"""Version of the Profile's content (its fields and their meaning), carried inside the Profile.
Schema 2 adds the optional action-unit map (``Profile.units``); schema 1 profiles, which have none,
are still read."""

PROFILE_SCHEMAS = (1, 2)
"""Profile schemas this build reads."""

FRAME_BUDGET_BYTES = 64
"""Design budget for one Frame payload, header included, with up to 24 appearance parameters."""

FRAME_MAX_BYTES = 512
"""Hard upper bound on any Frame payload; checked before unpacking."""

PROFILE_MAX_BYTES = 1024 * 1024
"""Hard upper bound on a Profile payload; checked before unpacking."""

MAX_APPEARANCE = 128
"""Most appearance parameters (the paper's C) a Frame or a range table may carry."""

N_POSE = 6
"""Pose genes P = [theta_x, theta_y, theta_z, t_x, t_y, s]."""

MAX_FRAME_FIELDS = 32
"""Longest Frame array accepted; fields past the known ones are ignored."""

MAX_AVATARS = 64
"""Most avatars (hence ATMs) one Profile may name."""

MAX_UNITS = 64
"""Most action units a Profile's action-unit map may name."""

MAX_ATM_DIM = 256
"""Largest number of rows (avatar parameters) or columns (gamer parameters) of one ATM."""

MAX_STR_LEN = 256
"""Longest string anywhere in a message (ids, hashes, names)."""

MAX_MAP_LEN = 64
"""Most entries in any msgpack map of a message."""

MAX_DEPTH = 4
"""Deepest nesting of containers in a Profile (a Frame is flat: depth 1)."""

MAX_ID_LEN = 64
"""Longest session, player or avatar id."""

SEQ_LIMIT = 2**32
"""Frame sequence numbers are in [0, SEQ_LIMIT)."""


class ProtocolError(ValueError):
    """A message or key that breaks the wire rules.

    ``reason`` is a short fixed word (``"oversize"``, ``"truncated"``, ``"version"``, ...) used to
    count rejections; the message says what exactly was wrong.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
