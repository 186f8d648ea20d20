"""The arm service."""
