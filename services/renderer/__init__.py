"""The renderer: subscriber, playout buffer, avatar drawing, outputs."""
