"""Wire messages, codec, quantisation, key expressions, limits (numpy and msgpack only)."""
