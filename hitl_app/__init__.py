"""hitl_app: human-in-the-loop studies of adaptive shared control as an LQ differential game."""

__version__ = "0.1.0"

__all__ = ["open_session", "read_session"]


def __getattr__(name: str):
    """``hitl_app.read_session(path).to_pandas(topic)`` for notebooks (and its alias
    ``open_session``), imported on first use: ``import hitl_app`` stays light (no pyarrow)."""
    if name in ("read_session", "open_session"):
        from hitl_app.session import export

        return getattr(export, name)
    raise AttributeError(f"module 'hitl_app' has no attribute {name!r}")
