"""Retargeting: key-expression selection and the appearance transformation matrix (paper sec. 5)."""
