"""hitl_app: human-in-the-loop studies of adaptive shared control as an LQ differential game."""

__version__ = "0.1.0"

__all__ = ["read_session"]


def __getattr__(name: str):
    """``hitl_app.read_session(path).to_pandas(topic)`` for notebooks
    (:func:`hitl_app.log.reader.read_session`), imported on first use: ``import hitl_app``
    stays light."""
    if name == "read_session":
        from hitl_app.log.reader import read_session

        return read_session
    raise AttributeError(f"module 'hitl_app' has no attribute {name!r}")
