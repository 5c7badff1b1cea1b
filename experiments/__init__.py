"""The paper's experiments as commands (``armm-experiment``): clients of a running daemon's public API."""
