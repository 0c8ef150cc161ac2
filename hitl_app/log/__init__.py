"""The session log: its layout, its writer, the one reader, recovery and the exports.

- :mod:`hitl_app.log.layout`: channels, schemas and record names (the layout, once);
- :mod:`hitl_app.log.paths`: a log's file name from the session's ids, never one that exists;
- :mod:`hitl_app.log.encoding`: a message's JSON bytes, without NaN or Infinity;
- :mod:`hitl_app.log.file` and :mod:`hitl_app.log.writer`: the MCAP file and the thread that
  writes it, crash-safe;
- :mod:`hitl_app.log.records`: the one MCAP parser (finished, crashed, damaged files);
- :mod:`hitl_app.log.reader`: :func:`read_session`, one :class:`SessionData` for every use;
- :mod:`hitl_app.log.meaning`: how a log ended, what its rows are, which ticks it lost;
- :mod:`hitl_app.log.listing`: one line about a log, for lists;
- :mod:`hitl_app.log.recover`: an indexed copy of a crashed log;
- :mod:`hitl_app.log.tables` and :mod:`hitl_app.log.export`: tidy tables, Parquet and CSV;
- :mod:`hitl_app.log.foxglove` and :mod:`hitl_app.log.foxglove_layout`: Foxglove copies and
  the layout every log carries.
"""

from hitl_app.log.reader import SessionData, read_session
from hitl_app.log.recover import recover_session
from hitl_app.log.writer import SessionLogWriter

__all__ = ["SessionData", "SessionLogWriter", "read_session", "recover_session"]
