"""Wire messages, codec, quantisation, key expressions and limits. Depends on numpy and msgpack only."""
