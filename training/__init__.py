"""wmgen.training: see the README. Filled in by later issues."""
