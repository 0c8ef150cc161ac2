"""Parameter sweeps and batch replay on Dask distributed (``hitl-app sweep``, ``replay DIR``).

- :mod:`~hitl_app.sweep.spec`: the sweep file (pydantic) and its expansion into tasks;
- :mod:`~hitl_app.sweep.measure`: the one adapter from a run or replay to a table row;
- :mod:`~hitl_app.sweep.tasks`: what a worker runs (BLAS pinned to one thread);
- :mod:`~hitl_app.sweep.store`: the resumable folder of parts and the tidy table;
- :mod:`~hitl_app.sweep.runner`: the Dask engine (``LocalCluster`` or ``--scheduler``);
- :mod:`~hitl_app.sweep.figures`: a figure per axis, metric against setting with CIs;
- :mod:`~hitl_app.sweep.batch`: ``hitl-app replay DIR``, a whole folder of logs.
"""

from hitl_app.sweep.runner import SweepResult, run_sweep
from hitl_app.sweep.spec import SweepSpec, load_sweep, plan_sweep, validate_sweep

__all__ = ["SweepResult", "SweepSpec", "load_sweep", "plan_sweep", "run_sweep", "validate_sweep"]
