"""hitl_app: human-in-the-loop studies of adaptive shared control as an LQ differential game."""

__version__ = "0.1.0"
