"""Fitting: objectives, GA (SOAAM), NSGA-II (MOAAM), the MOO->SOO switch, tracking (paper sec. 4)."""
