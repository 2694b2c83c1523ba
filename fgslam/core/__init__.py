"""Pure maths: geometry, alignment, metrics. No file I/O."""
