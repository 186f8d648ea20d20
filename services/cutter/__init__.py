"""The cutter service."""
