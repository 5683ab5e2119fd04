"""The Rerun dashboard (the only package that imports rerun)."""
