"""facecast: clone a player's face onto an avatar and stream it (Sattar et al. 2009)."""

__version__ = "0.1.0"
