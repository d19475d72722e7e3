"""Wire messages, codec, quantisation, key expressions, limits (numpy and msgpack only)."""

from .codec import RejectCounter, decode_frame, decode_profile, encode_frame, encode_profile
from .keys import frame_key, online_key, parse_key, pattern, profile_key, validate_id
from .limits import WIRE_VERSION, ProtocolError
from .messages import WIRE_MODES, Frame, Profile, UnitMap
from .quantize import QuantRange, Ranges, choose_bits, worst_case_error

__all__ = ["WIRE_MODES", "WIRE_VERSION", "Frame", "Profile", "ProtocolError", "QuantRange", "Ranges",
           "RejectCounter", "UnitMap", "choose_bits", "decode_frame", "decode_profile", "encode_frame",
           "encode_profile", "frame_key", "online_key", "parse_key", "pattern", "profile_key",
           "validate_id", "worst_case_error"]
