"""wmgen.viewer: see the README. Filled in by later issues."""
