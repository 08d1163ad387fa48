"""Pure, jittable array functions (no Flax, no I/O)."""
