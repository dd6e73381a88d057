"""Shared test harnesses and helpers (not tests): imported as ``helpers.NAME``."""
