"""One script per schema revision, oldest first (r1_baseline, r2_...)."""
