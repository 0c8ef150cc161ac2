"""Studies: a study file, its protocol (counterbalanced condition orders, practice, trials,
breaks, resume), simulated participants in parallel and the cross-session analysis.

- :mod:`hitl_app.study.config`: :class:`StudyConfig` (pydantic), built-in study presets,
  :func:`trial_config` (the :class:`~hitl_app.config.SessionConfig` of one trial);
- :mod:`hitl_app.study.protocol`: Latin squares, the participant's plan of steps, the state
  of a study folder, assignment and resume;
- :mod:`hitl_app.log.reader`: fast reading of only the channels a summary needs;
- :mod:`hitl_app.study.summary`: ``trials.csv``, ``stats.json``, ``comparison.png``;
- :mod:`hitl_app.study.simulated_study`: many simulated participants on all cores;
- :mod:`hitl_app.study.cli`: the ``study`` subcommands.
"""

from hitl_app.study.config import StudyConfig, load_study, study_names, trial_config
from hitl_app.study.protocol import (
    ParticipantPlan,
    Step,
    StudyState,
    assign_participant,
    latin_square,
    scan_study,
    study_folder,
)

__all__ = [
    "ParticipantPlan",
    "Step",
    "StudyConfig",
    "StudyState",
    "assign_participant",
    "latin_square",
    "load_study",
    "scan_study",
    "study_folder",
    "study_names",
    "trial_config",
]
