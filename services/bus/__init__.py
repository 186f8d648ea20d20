"""Zenoh session, typed pub/sub, request/reply and liveliness for every service."""
