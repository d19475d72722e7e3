"""Off-screen OpenGL (moderngl over EGL), shared by the studio and the renderer."""
