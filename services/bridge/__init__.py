"""Other apps' protocols (VMC over OSC), and recording and replay of sessions."""
