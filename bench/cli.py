"""Command-line interface (placeholder, filled below)."""


def main() -> int:
    return 0
