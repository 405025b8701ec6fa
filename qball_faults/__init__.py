"""Fault tooling: hostile input (fuzzing) and impaired links (network emulation)."""
